//! Networks on the backend interface, each an explicit forward/backward pair (no autodiff):
//! [`Linear`], [`Mlp`] heads and the [`Rnn`] summarizer (LSTM/GRU/VRNN), with their
//! parameters in [`Params`] sets. PyTorch's names, layouts, gate orders and default
//! initialisations throughout, so weights are interchangeable with `torch.nn`.

pub mod init;
pub mod linear;
pub mod mlp;
pub mod params;
pub mod rnn;

pub use init::HostRng;
pub use linear::Linear;
pub use mlp::{Mlp, MlpWork};
pub use params::{Clip, Params, ParamsBuilder};
pub use rnn::{Rnn, RnnState, RnnWork};
