//! The least-squares similarity between two point sets (Umeyama 1991).

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion};

/// The scale s and pose h minimising Σ |data_i − h·(s·model_i)|², or None for
/// fewer than three points or a degenerate (collinear) set.
pub fn similarity_fit(
    model: &[Point3<f64>],
    data: &[Point3<f64>],
) -> Option<(f64, Isometry3<f64>)> {
    let n = model.len();
    if n < 3 || data.len() != n {
        return None;
    }
    let mean =
        |p: &[Point3<f64>]| p.iter().map(|p| p.coords).sum::<nalgebra::Vector3<f64>>() / n as f64;
    let (mm, md) = (mean(model), mean(data));
    let mut cov = Matrix3::zeros();
    let mut var = 0.0;
    for (m, d) in model.iter().zip(data) {
        let (m, d) = (m.coords - mm, d.coords - md);
        cov += d * m.transpose();
        var += m.norm_squared();
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut s = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let sigma = svd.singular_values;
    if var < 1e-18 || sigma[1] < 1e-9 * sigma[0] {
        return None;
    }
    let r = u * s * v_t;
    let scale = (sigma[0] * s[(0, 0)] + sigma[1] * s[(1, 1)] + sigma[2] * s[(2, 2)]) / var;
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = md - scale * (rotation * mm);
    Some((
        scale,
        Isometry3::from_parts(Translation3::from(t), rotation),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn recovers_a_known_similarity() {
        let model: Vec<_> = (0..6)
            .map(|i| {
                Point3::new(
                    0.01 * i as f64,
                    (0.3 * i as f64).sin() * 0.02,
                    0.005 * (i * i) as f64,
                )
            })
            .collect();
        let h = Isometry3::new(Vector3::new(0.1, -0.2, 0.6), Vector3::new(0.2, -0.1, 0.4));
        let data: Vec<_> = model
            .iter()
            .map(|m| h * Point3::from(m.coords * 0.9))
            .collect();
        let (s, fit) = similarity_fit(&model, &data).unwrap();
        assert!((s - 0.9).abs() < 1e-12);
        assert!((fit.translation.vector - h.translation.vector).norm() < 1e-12);
        assert!(fit.rotation.angle_to(&h.rotation) < 1e-12);
        assert!(similarity_fit(&model[..2], &data[..2]).is_none());
    }
}
