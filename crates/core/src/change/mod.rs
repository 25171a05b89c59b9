//! Change between two campaigns of a plot (issue 32): what moved, grew or went between a
//! reference epoch and a later one. Each submodule is one method, pure like the stages (clouds
//! and typed params in, numbers and metrics out; the files are `io`'s, the use cases `app`'s).
pub mod m3c2;
