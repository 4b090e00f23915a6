//! Registering floorplans and keeping their tokens at hand: memory, then
//! the persisted copy, then a fresh encode.

use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use sha2::{Digest, Sha256};

use super::{blocking, App, ServiceError};
use crate::auth::Principal;
use crate::engine::decode::decode;
use crate::engine::preprocess::preprocess;
use crate::engine::Tokens;
use crate::floorplans::{CacheKey, FloorplanKey, Record};
use crate::infer::{Permit, StageTimes};
use crate::world::WorldTransform;

pub struct PutFloorplan {
    pub building: String,
    pub floor: String,
    pub image: Vec<u8>,
    pub pixels_per_meter: f64,
    pub world_transform: Option<WorldTransform>,
}

pub struct FloorplanInfo {
    pub record: Record,
    pub model: String,
}

pub struct PutOutcome {
    pub info: FloorplanInfo,
    pub created: bool,
    /// Per stage, the floorplan's decode included.
    pub times: StageTimes,
}

pub struct ListPage {
    pub floorplans: Vec<FloorplanInfo>,
    pub next_after: Option<(String, String)>,
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

impl App {
    pub fn key(&self, principal: &Principal, building: &str, floor: &str) -> Result<FloorplanKey, ServiceError> {
        Ok(FloorplanKey::new(&principal.tenant, building, floor)?)
    }

    fn cache_key(&self, key: &FloorplanKey, etag: &str) -> CacheKey {
        CacheKey {
            tenant: key.tenant.clone(),
            building: key.building.clone(),
            floor: key.floor.clone(),
            etag: etag.into(),
            model: self.spec.id.clone(),
        }
    }

    pub fn info(&self, record: Record) -> FloorplanInfo {
        FloorplanInfo { record, model: self.spec.id.clone() }
    }

    pub fn record(&self, key: &FloorplanKey) -> Result<Record, ServiceError> {
        self.registry
            .get(key)
            .ok_or_else(|| ServiceError::NotFound { building: key.building.clone(), floor: key.floor.clone() })
    }

    pub async fn put_floorplan(
        self: &Arc<Self>,
        principal: &Principal,
        cmd: PutFloorplan,
    ) -> Result<PutOutcome, ServiceError> {
        let key = self.key(principal, &cmd.building, &cmd.floor)?;
        let ppm = cmd.pixels_per_meter;
        if !(ppm.is_finite() && ppm > 0.0 && ppm <= 1e5) {
            return Err(ServiceError::invalid(
                "pixels_per_meter",
                format!("{ppm} is not a finite number in (0, 100000]"),
            ));
        }
        if let Some(t) = &cmd.world_transform {
            if !t.is_valid() {
                return Err(ServiceError::invalid("world_transform", "origin and rotation must be finite"));
            }
        }
        let permit = self.pool.admit()?;
        let limits = self.limits.floorplan;
        let norm = self.spec.normalize.clone();
        let size = self.spec.floorplan_size;
        let started = Instant::now();
        let (image, decoded) = blocking(move || {
            let d = decode(&cmd.image, &limits).map(|d| {
                let etag = hex::encode(Sha256::digest(&cmd.image));
                (preprocess(&d.rgb, size, &norm), d.format, etag)
            });
            (cmd.image, d)
        })
        .await?;
        let (input, format, etag) =
            decoded.map_err(|source| ServiceError::Decode { what: "floorplan image", source })?;
        let decode_time = started.elapsed();
        self.metrics.observe_stage(crate::metrics::stage::DECODE, decode_time.as_secs_f64());
        let geometry = input.geometry;
        let (tokens, times) = self.pool.encode_floorplan(&permit, input).await?;
        let record = Record {
            building_id: key.building.clone(),
            floor_id: key.floor.clone(),
            pixels_per_meter: ppm,
            world_transform: cmd.world_transform,
            width: geometry.width,
            height: geometry.height,
            etag: etag.clone(),
            format: format.as_str().into(),
            image_bytes: image.len() as u64,
            updated_unix_ms: now_ms(),
        };
        let tokens = Arc::new(tokens);
        let app = self.clone();
        let (k, r, t) = (key.clone(), record.clone(), tokens.clone());
        let created = blocking(move || -> Result<bool, ServiceError> {
            let created = app.registry.put(&k, r, &image)?;
            app.registry.save_tokens(&k, &etag, &app.spec.id, &t)?;
            Ok(created)
        })
        .await??;
        self.metrics.token_loads.with_label_values(&["encode"]).inc();
        self.cache.remove_floorplan(&key.tenant, &key.building, &key.floor);
        self.cache.insert(self.cache_key(&key, &record.etag), tokens);
        self.refresh_cache_gauges();
        self.metrics.floorplans.set(self.registry.len() as i64);
        tracing::info!(building = %key.building, floor = %key.floor, created, "floorplan stored");
        Ok(PutOutcome { info: self.info(record), created, times: StageTimes { decode: decode_time, ..times } })
    }

    pub async fn get_floorplan(
        self: &Arc<Self>,
        principal: &Principal,
        building: &str,
        floor: &str,
        include_image: bool,
    ) -> Result<(FloorplanInfo, Vec<u8>), ServiceError> {
        let key = self.key(principal, building, floor)?;
        let record = self.record(&key)?;
        let image = if include_image {
            let app = self.clone();
            let r = record.clone();
            blocking(move || app.registry.image(&key, &r)).await??.ok_or_else(|| {
                ServiceError::Internal(format!("the image of {building}/{floor} is missing from the store"))
            })?
        } else {
            Vec::new()
        };
        Ok((self.info(record), image))
    }

    pub fn list_floorplans(
        &self,
        principal: &Principal,
        building: Option<&str>,
        after: Option<(&str, &str)>,
        limit: usize,
    ) -> Result<ListPage, ServiceError> {
        if let Some(b) = building {
            crate::floorplans::check_id("building_id", b)?;
        }
        let (records, more) = self.registry.list(&principal.tenant, building, after, limit);
        let next_after = if more { records.last().map(|r| (r.building_id.clone(), r.floor_id.clone())) } else { None };
        Ok(ListPage { floorplans: records.into_iter().map(|r| self.info(r)).collect(), next_after })
    }

    pub async fn delete_floorplan(
        self: &Arc<Self>,
        principal: &Principal,
        building: &str,
        floor: &str,
    ) -> Result<(), ServiceError> {
        let key = self.key(principal, building, floor)?;
        let app = self.clone();
        let k = key.clone();
        let deleted = blocking(move || app.registry.delete(&k)).await??;
        if deleted.is_none() {
            return Err(ServiceError::NotFound { building: building.into(), floor: floor.into() });
        }
        self.cache.remove_floorplan(&key.tenant, &key.building, &key.floor);
        self.refresh_cache_gauges();
        self.metrics.floorplans.set(self.registry.len() as i64);
        Ok(())
    }

    /// The floorplan's tokens: from memory, else from the store, else
    /// encoded anew (and persisted). Also says how long an encode took.
    pub async fn floorplan_tokens(
        self: &Arc<Self>,
        permit: &Permit,
        key: &FloorplanKey,
        record: &Record,
    ) -> Result<(Arc<Tokens>, Duration), ServiceError> {
        let ck = self.cache_key(key, &record.etag);
        if let Some(tokens) = self.cache.get(&ck) {
            self.metrics.cache_hits.inc();
            return Ok((tokens, Duration::ZERO));
        }
        self.metrics.cache_misses.inc();
        if let Some(tokens) = self.load_persisted(key, record).await? {
            self.cache.insert(ck, tokens.clone());
            self.refresh_cache_gauges();
            return Ok((tokens, Duration::ZERO));
        }
        let app = self.clone();
        let (k, r) = (key.clone(), record.clone());
        let limits = self.limits.floorplan;
        let norm = self.spec.normalize.clone();
        let size = self.spec.floorplan_size;
        let input = blocking(move || -> Result<_, ServiceError> {
            let bytes = app.registry.image(&k, &r)?.ok_or_else(|| {
                ServiceError::Internal(format!("the image of {}/{} is missing from the store", k.building, k.floor))
            })?;
            let d = decode(&bytes, &limits)
                .map_err(|source| ServiceError::Decode { what: "stored floorplan image", source })?;
            Ok(preprocess(&d.rgb, size, &norm))
        })
        .await??;
        let (tokens, times) = self.pool.encode_floorplan(permit, input).await?;
        self.metrics.token_loads.with_label_values(&["encode"]).inc();
        let tokens = Arc::new(tokens);
        let app = self.clone();
        let (k, etag, t) = (key.clone(), record.etag.clone(), tokens.clone());
        if let Err(e) = blocking(move || app.registry.save_tokens(&k, &etag, &app.spec.id, &t)).await? {
            // The answer does not depend on it; the next restart re-encodes.
            tracing::warn!(error = %e, "could not persist floorplan tokens");
        }
        self.cache.insert(ck, tokens.clone());
        self.refresh_cache_gauges();
        Ok((tokens, times.floorplan_encode))
    }

    async fn load_persisted(
        self: &Arc<Self>,
        key: &FloorplanKey,
        record: &Record,
    ) -> Result<Option<Arc<Tokens>>, ServiceError> {
        let app = self.clone();
        let (k, etag) = (key.clone(), record.etag.clone());
        let loaded = blocking(move || {
            let loaded = app.registry.load_tokens(&k, &etag, &app.spec.id);
            if let Ok(Some(t)) = &loaded {
                if app.spec.fits_floorplan(t.rows, t.dim) {
                    // before the cache counts its bytes (a folded fusion plan is counted)
                    app.pool.engine().prepare_floorplan(t);
                }
            }
            loaded
        })
        .await?;
        let fits = |t: &Tokens| self.spec.fits_floorplan(t.rows, t.dim);
        match loaded {
            Ok(Some(t)) if fits(&t) => {
                self.metrics.token_loads.with_label_values(&["disk"]).inc();
                Ok(Some(Arc::new(t)))
            }
            Ok(_) => Ok(None),
            Err(e) => {
                tracing::warn!(error = %e, "ignoring unreadable persisted tokens");
                Ok(None)
            }
        }
    }

    /// Loads persisted tokens of every floorplan into memory, within the
    /// cache's budget, so the first frames after a restart are warm.
    pub async fn preload_tokens(self: &Arc<Self>) -> usize {
        let mut loaded = 0;
        let tenants_and_records = self.registry.all();
        for (key, record) in tenants_and_records {
            let Ok(Some(tokens)) = self.load_persisted(&key, &record).await else { continue };
            if self.cache.stats().bytes + tokens.bytes() > self.cache.capacity() {
                break;
            }
            self.cache.insert(self.cache_key(&key, &record.etag), tokens);
            loaded += 1;
        }
        self.refresh_cache_gauges();
        loaded
    }
}
