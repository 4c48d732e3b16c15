//! A trained policy run again, deterministic unless asked otherwise: [`eval`] scores episodes (and
//! a run's kept policies, `--curve`), [`render`] records them to MP4 or GIF, [`export`] writes
//! it as ONNX.
//!
//! Reads a run directory or a model file; never writes into a run but `eval --curve`'s
//! eval_curve.csv.

pub mod eval;
pub mod export;
pub mod render;
pub mod source;
