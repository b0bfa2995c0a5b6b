//! KITTI velodyne scans (`.bin`): N records of 4 little-endian f32, x y z reflectance.

use std::path::Path;

use super::{Decoded, Encoding, owned};
use crate::{CloudError, PointCloud};

const RECORD: usize = 16;

pub(super) fn decode(bytes: &[u8], path: &Path) -> Result<Decoded, CloudError> {
    if !bytes.len().is_multiple_of(RECORD) {
        return Err(CloudError::BinLength {
            path: owned(path),
            len: bytes.len(),
        });
    }
    let value = |record: &[u8], k: usize| {
        f32::from_le_bytes([
            record[4 * k],
            record[4 * k + 1],
            record[4 * k + 2],
            record[4 * k + 3],
        ])
    };
    let (points, intensity) = bytes
        .chunks_exact(RECORD)
        .map(|record| {
            (
                [value(record, 0), value(record, 1), value(record, 2)],
                value(record, 3),
            )
        })
        .unzip();
    Ok(Decoded {
        cloud: PointCloud {
            points,
            intensity: Some(intensity),
            ..PointCloud::default()
        },
        encoding: Encoding::Binary,
        fields: ["x", "y", "z", "intensity"].map(String::from).to_vec(),
    })
}

/// Writes xyz + intensity (0 where the cloud has none).
pub(super) fn encode(cloud: &PointCloud) -> Vec<u8> {
    let mut out = Vec::with_capacity(cloud.len() * RECORD);
    for (i, point) in cloud.points.iter().enumerate() {
        let intensity = cloud.intensity.as_ref().map_or(0.0, |v| v[i]);
        for v in [point[0], point[1], point[2], intensity] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}
