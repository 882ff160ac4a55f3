//! The built-in model sizes: each names a CLIP configuration (of the seeded SYNTHETIC
//! backbone) and the policy configuration whose backbone block matches it. The one place
//! the names `default`, `tiny` and `sim` are written.

use crate::clip::ClipConfig;
use crate::config::{BackboneBlock, PolicyConfig};
use crate::error::ModelError;

/// A built-in size: `default` (CLIP ViT-B/16 shapes and docs/model.md's heads), `tiny` (the
/// tests' configuration) or `sim` (the simulated benchmark's: tiny shapes at 112 pixels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ModelSize {
    Default,
    Tiny,
    Sim,
}

impl ModelSize {
    pub const ALL: [Self; 3] = [Self::Default, Self::Tiny, Self::Sim];

    /// The name on the command line and in result files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Default => "default",
            Self::Tiny => "tiny",
            Self::Sim => "sim",
        }
    }

    /// What the backbone's shapes are, for labels.
    pub fn shapes(self) -> &'static str {
        match self {
            Self::Default => "openai/clip-vit-base-patch16 shapes",
            Self::Tiny => "tiny shapes",
            Self::Sim => "tiny shapes at 112 pixels",
        }
    }

    pub fn clip(self) -> ClipConfig {
        match self {
            Self::Default => ClipConfig::vit_b16(),
            Self::Tiny => ClipConfig::tiny(),
            Self::Sim => ClipConfig::sim(),
        }
    }

    pub fn policy(self) -> PolicyConfig {
        match self {
            Self::Default => PolicyConfig::default_config(),
            Self::Tiny => PolicyConfig::tiny(),
            Self::Sim => PolicyConfig::sim(),
        }
    }

    /// The size whose backbone has this block (the three have different shapes).
    pub fn of_block(block: &BackboneBlock) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.clip().block() == *block)
    }
}

impl std::fmt::Display for ModelSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ModelSize {
    type Err = ModelError;

    fn from_str(s: &str) -> Result<Self, ModelError> {
        Self::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Self::ALL.iter().map(|m| m.name()).collect();
            ModelError::config("size", format!("'{s}': expected {}", names.join(", ")))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_parses_back_and_every_policy_fits_its_backbone() {
        for s in ModelSize::ALL {
            assert_eq!(s.name().parse::<ModelSize>().ok(), Some(s));
            assert_eq!(s.policy().backbone, s.clip().block(), "{s}");
            assert_eq!(ModelSize::of_block(&s.clip().block()), Some(s));
        }
        assert!("vit-b16".parse::<ModelSize>().is_err());
    }
}
