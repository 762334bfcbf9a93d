//! Subcommands of the `ofvl` binary, one file each.

pub mod solve_pose;
