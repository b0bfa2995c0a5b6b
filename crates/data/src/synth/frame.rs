//! The local frame furniture and clutter are built in ([`Frame`]), with the primitives it places.

use nalgebra::{Point3, Rotation3, Vector3};

use super::raycast::Primitive;

/// A local frame on the floor plan: `origin`, rotated by `yaw` about +z. Furniture is built in
/// its frame with local +y pointing into the room.
#[derive(Debug, Clone, Copy)]
pub(super) struct Frame {
    pub(super) origin: Point3<f64>,
    pub(super) yaw: f64,
}

impl Frame {
    pub(super) fn at(&self, x: f64, y: f64, z: f64) -> Point3<f64> {
        let (s, c) = self.yaw.sin_cos();
        Point3::new(
            self.origin.x + c * x - s * y,
            self.origin.y + s * x + c * y,
            self.origin.z + z,
        )
    }

    pub(super) fn child(&self, x: f64, y: f64, z: f64, yaw: f64) -> Frame {
        Frame {
            origin: self.at(x, y, z),
            yaw: self.yaw + yaw,
        }
    }

    pub(super) fn rotation(&self) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), self.yaw)
    }

    /// The box `[min, max]` of the local frame.
    pub(super) fn cuboid(&self, min: [f64; 3], max: [f64; 3]) -> Primitive {
        Primitive::Box {
            center: self.at(
                (min[0] + max[0]) / 2.0,
                (min[1] + max[1]) / 2.0,
                (min[2] + max[2]) / 2.0,
            ),
            half: Vector3::new(
                (max[0] - min[0]) / 2.0,
                (max[1] - min[1]) / 2.0,
                (max[2] - min[2]) / 2.0,
            ),
            yaw: self.yaw,
        }
    }

    /// A box of half extents `half` centred at local `(x, y, z)`, tilted by `tilt` (in the
    /// local frame) before the frame's yaw.
    pub(super) fn tilted(
        &self,
        x: f64,
        y: f64,
        z: f64,
        half: Vector3<f64>,
        tilt: Rotation3<f64>,
    ) -> Primitive {
        Primitive::OrientedBox {
            center: self.at(x, y, z),
            half,
            rotation: self.rotation() * tilt,
        }
    }

    pub(super) fn cylinder(&self, x: f64, y: f64, z: f64, radius: f64, height: f64) -> Primitive {
        Primitive::Cylinder {
            base: self.at(x, y, z),
            radius,
            height,
        }
    }

    /// A cylinder from local `(x, y, z)` along the local direction `axis`.
    pub(super) fn rod(
        &self,
        x: f64,
        y: f64,
        z: f64,
        axis: Vector3<f64>,
        radius: f64,
        length: f64,
    ) -> Primitive {
        Primitive::OrientedCylinder {
            base: self.at(x, y, z),
            axis: self.rotation() * axis.normalize(),
            radius,
            height: length,
        }
    }

    pub(super) fn ellipsoid(&self, x: f64, y: f64, z: f64, radii: Vector3<f64>) -> Primitive {
        Primitive::Ellipsoid {
            center: self.at(x, y, z),
            radii,
            rotation: self.rotation(),
        }
    }
}
