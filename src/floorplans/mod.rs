//! Registered floorplans: their names, metadata and images in a blob store,
//! an in-memory index of the metadata, and the encoded-token cache.

pub mod blob;
pub mod cache;
pub mod registry;

pub use blob::{BlobStore, LocalDir};
pub use cache::{CacheKey, TokenCache};
pub use registry::{Registry, StoreError};

use serde::{Deserialize, Serialize};

use crate::world::WorldTransform;

/// Tenant used when the server runs without authentication.
pub const DEFAULT_TENANT: &str = "default";

/// A floorplan's name. Ids are checked so that they are safe as path
/// components and as keys in any object store.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FloorplanKey {
    pub tenant: String,
    pub building: String,
    pub floor: String,
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("{field} {value:?} is not a valid id: use 1 to 128 characters of A-Z a-z 0-9 . _ - not starting with '.'")]
pub struct InvalidId {
    pub field: &'static str,
    pub value: String,
}

pub fn check_id(field: &'static str, value: &str) -> Result<(), InvalidId> {
    let ok = (1..=128).contains(&value.len())
        && !value.starts_with('.')
        && value.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(())
    } else {
        Err(InvalidId { field, value: value.chars().take(140).collect() })
    }
}

impl FloorplanKey {
    pub fn new(tenant: &str, building: &str, floor: &str) -> Result<Self, InvalidId> {
        check_id("tenant", tenant)?;
        check_id("building_id", building)?;
        check_id("floor_id", floor)?;
        Ok(FloorplanKey { tenant: tenant.into(), building: building.into(), floor: floor.into() })
    }

    fn folder(&self) -> String {
        format!("floorplans/{}/{}/{}/", self.tenant, self.building, self.floor)
    }
}

/// What is stored about a floorplan (meta.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    pub building_id: String,
    pub floor_id: String,
    pub pixels_per_meter: f64,
    pub world_transform: Option<WorldTransform>,
    pub width: u32,
    pub height: u32,
    /// sha256 of the image bytes, lower-case hex.
    pub etag: String,
    pub format: String,
    pub image_bytes: u64,
    pub updated_unix_ms: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_checked() {
        assert!(FloorplanKey::new("default", "demo", "1").is_ok());
        assert!(FloorplanKey::new("t", "HQ-north_2.b", "B1").is_ok());
        for bad in ["", ".hidden", "a/b", "..", "a b", &"x".repeat(129), "é"] {
            let err = FloorplanKey::new("t", bad, "1").unwrap_err();
            assert_eq!(err.field, "building_id");
        }
    }
}
