//! Circular standard deviation of a von Mises distribution,
//! `sqrt(-2 ln A(kappa))` with `A = I1/I0`, computed without overflow (the
//! Bessel functions are taken exponentially scaled) and without losing
//! `1 - A` to cancellation when kappa is large.

/// `A(kappa) = I1(kappa) / I0(kappa)`, the mean resultant length.
pub fn bessel_ratio(kappa: f64) -> f64 {
    1.0 - one_minus_ratio(kappa)
}

/// `1 - A(kappa)`, accurate for large kappa where `A` rounds towards 1.
fn one_minus_ratio(kappa: f64) -> f64 {
    let k = kappa.max(0.0);
    if k > 100.0 {
        // Asymptotic series of 1 - I1/I0; its error at k = 100 is ~1e-12.
        let r = 1.0 / k;
        return r * (0.5 + r * (0.125 + r * (0.125 + r * (25.0 / 128.0 + r * 13.0 / 32.0))));
    }
    1.0 - i1e(k) / i0e(k)
}

/// Circular standard deviation in radians (infinite for kappa = 0).
pub fn circular_std(kappa: f64) -> f64 {
    let u = one_minus_ratio(kappa);
    if u >= 1.0 {
        return f64::INFINITY;
    }
    (-2.0 * (-u).ln_1p()).sqrt()
}

/// The yaw standard deviation reported to clients, in degrees, capped at
/// 180 (no information about the heading).
pub fn yaw_std_deg(kappa: f64) -> f64 {
    circular_std(kappa).to_degrees().min(180.0)
}

// Abramowitz & Stegun 9.8.1-9.8.4 (|relative error| < 2e-7), scaled by
// exp(-x) so that large x does not overflow.
fn i0e(x: f64) -> f64 {
    if x <= 3.75 {
        let t = (x / 3.75).powi(2);
        let p = 1.0
            + t * (3.515_622_9
                + t * (3.089_942_4 + t * (1.206_749_2 + t * (0.265_973_2 + t * (0.036_076_8 + t * 0.004_581_3)))));
        p * (-x).exp()
    } else {
        let t = 3.75 / x;
        let p = 0.398_942_28
            + t * (0.013_285_92
                + t * (0.002_253_19
                    + t * (-0.001_575_65
                        + t * (0.009_162_81
                            + t * (-0.020_577_06 + t * (0.026_355_37 + t * (-0.016_476_33 + t * 0.003_923_77)))))));
        p / x.sqrt()
    }
}

fn i1e(x: f64) -> f64 {
    if x <= 3.75 {
        let t = (x / 3.75).powi(2);
        let p = 0.5
            + t * (0.878_905_94
                + t * (0.514_988_69 + t * (0.150_849_34 + t * (0.026_587_33 + t * (0.003_015_32 + t * 0.000_324_11)))));
        x * p * (-x).exp()
    } else {
        let t = 3.75 / x;
        let p = 0.398_942_28
            + t * (-0.039_880_24
                + t * (-0.003_620_18
                    + t * (0.001_638_01
                        + t * (-0.010_315_55
                            + t * (0.022_829_67 + t * (-0.028_953_12 + t * (0.017_876_54 - t * 0.004_200_59)))))));
        p / x.sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ratio_matches_known_values() {
        // scipy.special.i1(k) / scipy.special.i0(k)
        for (k, a) in
            [(0.5, 0.242_499_6), (1.0, 0.446_390_0), (3.75, 0.853_170_5), (10.0, 0.948_599_8), (50.0, 0.989_949_0)]
        {
            assert!((bessel_ratio(k) - a).abs() < 2e-6, "A({k}) = {} != {a}", bessel_ratio(k));
        }
        assert_eq!(bessel_ratio(0.0), 0.0);
    }

    #[test]
    fn large_kappa_is_continuous_and_behaves_like_a_gaussian() {
        let below = one_minus_ratio(100.0 - 1e-9);
        let above = one_minus_ratio(100.0 + 1e-9);
        assert!((below - above).abs() / above < 5e-4, "{below} vs {above}");
        // For large kappa the std tends to 1/sqrt(kappa).
        for k in [1e3, 1e6, 1e12] {
            let s = circular_std(k);
            assert!((s * k.sqrt() - 1.0).abs() < 1e-3, "k={k} s={s}");
        }
    }

    #[test]
    fn std_is_monotone_and_capped() {
        let mut prev = f64::INFINITY;
        for i in 0..2000 {
            let k = 0.01 * f64::from(i) * f64::from(i) / 10.0;
            let s = circular_std(k);
            assert!(s.is_finite() || k == 0.0);
            assert!(s <= prev, "not decreasing at k={k}");
            prev = s;
        }
        assert_eq!(yaw_std_deg(0.0), 180.0);
        assert_eq!(yaw_std_deg(0.01), 180.0);
        assert!((yaw_std_deg(64.0) - 7.2).abs() < 0.1);
    }
}
