//! The floorplan index over a blob store. Layout, per floorplan folder
//! `floorplans/<tenant>/<building>/<floor>/`:
//!
//! - `image-<etag>`: the uploaded bytes;
//! - `tokens-<etag>-<model>.bin`: encoded tokens, so a restart is warm;
//! - `meta.json`: the `Record`, written last. It is the commit point: a
//!   crash before it leaves the previous version intact.
//!
//! Metadata is held in memory (loaded at start, written through); writes
//! are serialised, reads never touch the store.

use std::collections::BTreeMap;
use std::io;
use std::ops::Bound;
use std::sync::{Arc, Mutex, RwLock};

use sha2::{Digest, Sha256};

use super::{BlobStore, FloorplanKey, Record};
use crate::engine::Tokens;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("floorplan store: {context}: {source}")]
    Io { context: String, source: io::Error },
    #[error("floorplan store: {key} is corrupt: {reason}")]
    Corrupt { key: String, reason: String },
}

fn io_err(context: impl Into<String>) -> impl FnOnce(io::Error) -> StoreError {
    let context = context.into();
    move |source| StoreError::Io { context, source }
}

const TOKENS_MAGIC: &[u8; 8] = b"FLTOKv01";

pub struct Registry {
    store: Arc<dyn BlobStore>,
    index: RwLock<BTreeMap<FloorplanKey, Record>>,
    writes: Mutex<()>,
}

fn image_key(key: &FloorplanKey, etag: &str) -> String {
    format!("{}image-{etag}", key.folder())
}

fn tokens_key(key: &FloorplanKey, etag: &str, model: &str) -> String {
    let model_hash = hex::encode(&Sha256::digest(model.as_bytes())[..6]);
    format!("{}tokens-{etag}-{model_hash}.bin", key.folder())
}

impl Registry {
    /// Loads the index from the store.
    pub fn open(store: Arc<dyn BlobStore>) -> Result<Self, StoreError> {
        let index = load_index(&*store)?;
        Ok(Registry { store, index: RwLock::new(index), writes: Mutex::new(()) })
    }

    /// Re-reads the index from the store, to see what other replicas
    /// sharing it have written. Returns the number of floorplans.
    pub fn refresh(&self) -> Result<usize, StoreError> {
        // Our own writes wait, so none is lost between the read and the swap.
        let _serial = self.writes.lock().unwrap_or_else(|e| e.into_inner());
        let index = load_index(&*self.store)?;
        let n = index.len();
        *self.index.write().unwrap_or_else(|e| e.into_inner()) = index;
        Ok(n)
    }

    pub fn len(&self) -> usize {
        self.index.read().unwrap_or_else(|e| e.into_inner()).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every floorplan of every tenant.
    pub fn all(&self) -> Vec<(FloorplanKey, Record)> {
        let index = self.index.read().unwrap_or_else(|e| e.into_inner());
        index.iter().map(|(k, r)| (k.clone(), r.clone())).collect()
    }

    pub fn get(&self, key: &FloorplanKey) -> Option<Record> {
        self.index.read().unwrap_or_else(|e| e.into_inner()).get(key).cloned()
    }

    /// Stores the image, then the record. Returns true when the name is new.
    pub fn put(&self, key: &FloorplanKey, record: Record, image: &[u8]) -> Result<bool, StoreError> {
        let _serial = self.writes.lock().unwrap_or_else(|e| e.into_inner());
        let previous = self.get(key);
        let ikey = image_key(key, &record.etag);
        self.store.put(&ikey, image).map_err(io_err(format!("writing {ikey}")))?;
        let meta = serde_json::to_vec_pretty(&record)
            .map_err(|e| StoreError::Corrupt { key: key.folder(), reason: e.to_string() })?;
        let mkey = format!("{}meta.json", key.folder());
        self.store.put(&mkey, &meta).map_err(io_err(format!("writing {mkey}")))?;
        let etag = record.etag.clone();
        self.index.write().unwrap_or_else(|e| e.into_inner()).insert(key.clone(), record);
        if let Some(old) = &previous {
            if old.etag != etag {
                self.remove_blobs(key, |name| name.contains(&old.etag))?;
            }
        }
        Ok(previous.is_none())
    }

    pub fn image(&self, key: &FloorplanKey, record: &Record) -> Result<Option<Vec<u8>>, StoreError> {
        let ikey = image_key(key, &record.etag);
        self.store.get(&ikey).map_err(io_err(format!("reading {ikey}")))
    }

    /// Deletes the record (the commit point) first, then the blobs.
    pub fn delete(&self, key: &FloorplanKey) -> Result<Option<Record>, StoreError> {
        let _serial = self.writes.lock().unwrap_or_else(|e| e.into_inner());
        let Some(old) = self.get(key) else { return Ok(None) };
        let mkey = format!("{}meta.json", key.folder());
        self.store.delete(&mkey).map_err(io_err(format!("deleting {mkey}")))?;
        self.index.write().unwrap_or_else(|e| e.into_inner()).remove(key);
        self.remove_blobs(key, |_| true)?;
        Ok(Some(old))
    }

    fn remove_blobs(&self, key: &FloorplanKey, doomed: impl Fn(&str) -> bool) -> Result<(), StoreError> {
        let folder = key.folder();
        for blob in self.store.list(&folder).map_err(io_err(format!("listing {folder}")))? {
            let name = blob.rsplit('/').next().unwrap_or_default();
            if name != "meta.json" && doomed(name) {
                self.store.delete(&blob).map_err(io_err(format!("deleting {blob}")))?;
            }
        }
        Ok(())
    }

    /// A page of a tenant's floorplans in (building, floor) order, after
    /// the given position; `more` tells whether another page follows.
    pub fn list(
        &self,
        tenant: &str,
        building: Option<&str>,
        after: Option<(&str, &str)>,
        limit: usize,
    ) -> (Vec<Record>, bool) {
        let index = self.index.read().unwrap_or_else(|e| e.into_inner());
        let key = |b: &str, f: &str| FloorplanKey { tenant: tenant.into(), building: b.into(), floor: f.into() };
        let start = match after {
            Some((b, f)) => Bound::Excluded(key(b, f)),
            None => Bound::Included(key(building.unwrap_or(""), "")),
        };
        let mut page: Vec<Record> = index
            .range((start, Bound::Unbounded))
            .take_while(|(k, _)| k.tenant == tenant && building.is_none_or(|b| k.building == b))
            .take(limit + 1)
            .map(|(_, r)| r.clone())
            .collect();
        let more = page.len() > limit;
        page.truncate(limit);
        (page, more)
    }

    pub fn load_tokens(&self, key: &FloorplanKey, etag: &str, model: &str) -> Result<Option<Tokens>, StoreError> {
        let tkey = tokens_key(key, etag, model);
        let Some(bytes) = self.store.get(&tkey).map_err(io_err(format!("reading {tkey}")))? else {
            return Ok(None);
        };
        decode_tokens(&bytes).map(Some).map_err(|reason| StoreError::Corrupt { key: tkey, reason })
    }

    pub fn save_tokens(&self, key: &FloorplanKey, etag: &str, model: &str, tokens: &Tokens) -> Result<(), StoreError> {
        let tkey = tokens_key(key, etag, model);
        self.store.put(&tkey, &encode_tokens(tokens)).map_err(io_err(format!("writing {tkey}")))
    }
}

fn load_index(store: &dyn BlobStore) -> Result<BTreeMap<FloorplanKey, Record>, StoreError> {
    let mut index = BTreeMap::new();
    for blob in store.list("floorplans/").map_err(io_err("listing floorplans"))? {
        let parts: Vec<&str> = blob.split('/').collect();
        let [_, tenant, building, floor, "meta.json"] = parts[..] else { continue };
        let Ok(key) = FloorplanKey::new(tenant, building, floor) else { continue };
        // Gone between the listing and the read: deleted meanwhile.
        let Some(bytes) = store.get(&blob).map_err(io_err(format!("reading {blob}")))? else { continue };
        let record: Record = serde_json::from_slice(&bytes)
            .map_err(|e| StoreError::Corrupt { key: blob.clone(), reason: e.to_string() })?;
        index.insert(key, record);
    }
    Ok(index)
}

fn encode_tokens(tokens: &Tokens) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + tokens.bytes());
    out.extend_from_slice(TOKENS_MAGIC);
    out.extend_from_slice(&(tokens.rows as u32).to_le_bytes());
    out.extend_from_slice(&(tokens.dim as u32).to_le_bytes());
    for v in tokens.data() {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

fn decode_tokens(bytes: &[u8]) -> Result<Tokens, String> {
    if bytes.len() < 16 || &bytes[..8] != TOKENS_MAGIC {
        return Err("not a token file".into());
    }
    let word = |at: usize| u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]) as usize;
    let (rows, dim) = (word(8), word(12));
    let body = &bytes[16..];
    if rows.checked_mul(dim).and_then(|n| n.checked_mul(4)) != Some(body.len()) {
        return Err(format!("{rows}x{dim} tokens need {} bytes, found {}", rows * dim * 4, body.len()));
    }
    let data = body.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok(Tokens::new(rows, dim, data))
}

#[cfg(test)]
mod tests;
