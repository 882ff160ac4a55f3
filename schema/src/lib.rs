//! The wire contract (issue 3).
