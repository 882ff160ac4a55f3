//! Command-line values shared by the binaries.

use clap::builder::{PossibleValuesParser, TypedValueParser};

/// A clap value parser that accepts the names of `values` (listed as the possible values in
/// `--help`) and gives the value of that name: `one_of(&[ModelSize::Default,
/// ModelSize::Tiny], ModelSize::name)` for a flag that takes two of the three sizes.
pub fn one_of<T: Copy + Send + Sync + 'static>(
    values: &'static [T],
    name: fn(T) -> &'static str,
) -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(values.iter().map(|&v| name(v))).try_map(move |s| {
        values.iter().copied().find(|&v| name(v) == s).ok_or_else(|| format!("'{s}' is not one of the values"))
    })
}
