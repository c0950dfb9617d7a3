//! Timings, each beside a reference run on the same inputs: the policy step's routines
//! ([`policy_step`], `gcl bench`, against NumPy and the GPS code), the IOC step ([`ioc`]) and a
//! GCL iteration's parts ([`train`], `gcl bench-train`).

pub mod ioc;
pub mod policy_step;
pub mod train;
