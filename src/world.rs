//! The optional world frame of a floorplan. The plan frame is the image's
//! (x right, y down, meters); the world frame is right-handed with y up.
//! `world = origin + R(rotation) * (x, -y)`, and yaw turns by the rotation.
//! The same text is in proto/floorloc/v1/common.proto and the README.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WorldTransform {
    pub origin_x_m: f64,
    pub origin_y_m: f64,
    pub rotation_deg: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldPose {
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_deg: f64,
}

impl WorldTransform {
    pub fn is_valid(&self) -> bool {
        self.origin_x_m.is_finite() && self.origin_y_m.is_finite() && self.rotation_deg.is_finite()
    }

    /// Maps a plan position (meters, y down) and plan yaw (degrees) to the world.
    pub fn apply(&self, x_m: f64, y_m: f64, yaw_deg: f64) -> WorldPose {
        let (s, c) = self.rotation_deg.to_radians().sin_cos();
        WorldPose {
            x_m: self.origin_x_m + c * x_m + s * y_m,
            y_m: self.origin_y_m + s * x_m - c * y_m,
            yaw_deg: wrap_degrees(yaw_deg + self.rotation_deg),
        }
    }
}

/// Wraps an angle in degrees to (-180, 180].
pub fn wrap_degrees(d: f64) -> f64 {
    let w = d.rem_euclid(360.0);
    if w > 180.0 {
        w - 360.0
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: WorldPose, b: (f64, f64, f64)) -> bool {
        (a.x_m - b.0).abs() < 1e-9 && (a.y_m - b.1).abs() < 1e-9 && (a.yaw_deg - b.2).abs() < 1e-9
    }

    #[test]
    fn identity_rotation_flips_y() {
        let t = WorldTransform { origin_x_m: 100.0, origin_y_m: 50.0, rotation_deg: 0.0 };
        // 2 m right of and 3 m below the top-left corner.
        assert!(close(t.apply(2.0, 3.0, 30.0), (102.0, 47.0, 30.0)));
    }

    #[test]
    fn rotation_turns_positions_and_yaw_alike() {
        let t = WorldTransform { origin_x_m: 0.0, origin_y_m: 0.0, rotation_deg: 90.0 };
        // Plan +x (yaw 0) becomes world +y (yaw 90).
        assert!(close(t.apply(1.0, 0.0, 0.0), (0.0, 1.0, 90.0)));
        // Plan "up" (y = -1 m, yaw 90) becomes world -x (yaw 180).
        assert!(close(t.apply(0.0, -1.0, 90.0), (-1.0, 0.0, 180.0)));
    }

    #[test]
    fn degrees_wrap_to_the_api_range() {
        assert_eq!(wrap_degrees(-180.0), 180.0);
        assert_eq!(wrap_degrees(540.0), 180.0);
        assert_eq!(wrap_degrees(-190.0), 170.0);
        assert_eq!(wrap_degrees(0.0), 0.0);
    }
}
