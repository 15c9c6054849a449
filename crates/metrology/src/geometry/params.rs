//! The seven parameters of the paper's TGV template, in µm, with their checks.

use serde::{Deserialize, Serialize};

use super::GeometryError;

/// A through-glass via as the paper parametrises it. Lengths in µm.
///
/// z runs from 0 (bottom) to `height` (top); the waist sits at
/// `z_w = waist_ratio · height`. `w_lower` and `w_upper` are the radii of the
/// middle control points of the lower and upper parabola: they set how the
/// outline bulges between the openings and the waist.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TgvParams {
    pub d_top: f64,
    pub d_waist: f64,
    pub d_bottom: f64,
    pub height: f64,
    pub waist_ratio: f64,
    pub w_lower: f64,
    pub w_upper: f64,
}

impl Default for TgvParams {
    /// The paper's template. The paper gives no widths; these make the analytic
    /// volume 440,563 µm³, within 0.002 % of its reported 440,555.48 µm³.
    fn default() -> Self {
        Self {
            d_top: 44.57,
            d_waist: 25.22,
            d_bottom: 45.49,
            height: 460.0,
            waist_ratio: 0.5,
            w_lower: 16.66,
            w_upper: 16.43,
        }
    }
}

impl TgvParams {
    /// The waist height z_w in µm.
    pub fn z_waist(&self) -> f64 {
        self.waist_ratio * self.height
    }

    /// Checks every value; the error names the parameter and says what was expected.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let lengths = [
            ("d_top", self.d_top),
            ("d_waist", self.d_waist),
            ("d_bottom", self.d_bottom),
            ("height", self.height),
            ("w_lower", self.w_lower),
            ("w_upper", self.w_upper),
        ];
        for (name, value) in lengths {
            if !(value.is_finite() && value > 0.0) {
                return Err(GeometryError::InvalidParameter {
                    name,
                    value,
                    expected: "a positive, finite length in µm",
                });
            }
        }
        if !(self.waist_ratio > 0.0 && self.waist_ratio < 1.0) {
            return Err(GeometryError::InvalidParameter {
                name: "waist_ratio",
                value: self.waist_ratio,
                expected: "a ratio strictly between 0 and 1",
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_names_the_bad_parameter() {
        assert!(TgvParams::default().validate().is_ok());
        let bad = TgvParams { d_waist: -1.0, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("d_waist"));
        let bad = TgvParams { height: f64::NAN, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("height"));
        let bad = TgvParams { waist_ratio: 1.0, ..Default::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("waist_ratio"));
    }
}
