//! Client library for vendor drivers (issue 3).
