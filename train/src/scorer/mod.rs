//! NAVSIM-style PDM scorer.

pub mod cli;
