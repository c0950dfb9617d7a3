//! Files: safetensors tensors ([`tensor_file`]), demonstrations ([`demos`]) and the loops'
//! checkpoints ([`checkpoint`] for the policy step, [`gcl_checkpoint`] for guided cost learning).
//! Every file is written atomically ([`crate::run::write_atomic`]).

pub mod checkpoint;
pub mod demos;
pub mod gcl_checkpoint;
pub mod tensor_file;
