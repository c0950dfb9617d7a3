//! What a run leaves for people to look at: its figures ([`plot`], PNG) and the Markdown tables
//! of its results ([`table`]).

pub mod plot;
pub mod table;
