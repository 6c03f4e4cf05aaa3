//! Gaussian pixel noise by inverse transform: 16 random bits pick one of
//! 65 536 equiprobable slices of the standard normal, represented by its
//! median. Every deviate is drawn afresh; only the quantile function is
//! tabulated. The tails are cut at ±4.3 σ, which removes 0.03 % of σ.

use std::sync::OnceLock;

use statrs::distribution::{ContinuousCDF, Normal};

/// Slices of the normal: one per 16-bit draw.
pub const LEVELS: usize = 1 << 16;

/// The standard normal's quantiles at (i + ½) / LEVELS.
fn unit() -> &'static [f32] {
    static UNIT: OnceLock<Vec<f32>> = OnceLock::new();
    UNIT.get_or_init(|| {
        let normal = Normal::standard();
        (0..LEVELS)
            .map(|i| normal.inverse_cdf((i as f64 + 0.5) / LEVELS as f64) as f32)
            .collect()
    })
}

/// The quantile table scaled to one σ, kept while σ stays.
#[derive(Default)]
pub struct NoiseTable {
    sigma: f32,
    scaled: Vec<f32>,
}

impl NoiseTable {
    /// Deviates of standard deviation `sigma`, indexed by a 16-bit draw.
    pub fn scaled(&mut self, sigma: f32) -> &[f32; LEVELS] {
        if self.sigma != sigma || self.scaled.len() != LEVELS {
            self.scaled.clear();
            self.scaled.extend(unit().iter().map(|z| sigma * z));
            self.sigma = sigma;
        }
        self.scaled
            .as_slice()
            .try_into()
            .expect("the table has LEVELS entries")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_has_unit_variance_and_symmetry() {
        let t = unit();
        let var = t.iter().map(|z| (*z as f64).powi(2)).sum::<f64>() / LEVELS as f64;
        assert!((var - 1.0).abs() < 2e-3, "variance {var}");
        assert!((t[0] + t[LEVELS - 1]).abs() < 1e-6);
        assert!(t.windows(2).all(|w| w[0] < w[1]), "quantiles increase");
        assert!(t[0] < -4.2 && t[0] > -4.4, "lowest {}", t[0]);
    }
}
