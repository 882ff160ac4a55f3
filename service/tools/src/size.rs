//! The two sizes of the embedded SYNTHETIC model, as the `lmoe demo` and `lmoe-bench`
//! flags name them.

/// `--size default|tiny`.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Size {
    /// CLIP ViT-B/16 and the docs/model.md heads.
    Default,
    /// The tests' tiny configuration.
    Tiny,
}

impl Size {
    /// The name on the command line (`--size`, and `lmoe serve --backbone`) and in result
    /// files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Default => "default",
            Self::Tiny => "tiny",
        }
    }

    /// The synthetic backbone's size (`Backbone::synthetic`, `lmoe make-backbone --size`).
    pub fn backbone(self) -> &'static str {
        match self {
            Self::Default => "vit-b16",
            Self::Tiny => "tiny",
        }
    }
}

impl std::fmt::Display for Size {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
