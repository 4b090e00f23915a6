//! Encoded floorplan tokens in memory, bounded by bytes, least recently
//! used out first. The key holds the etag and the model, so a replaced
//! floorplan or another model can never be served stale tokens.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

use crate::engine::Tokens;

#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct CacheKey {
    pub tenant: String,
    pub building: String,
    pub floor: String,
    pub etag: String,
    pub model: String,
}

struct Entry {
    tokens: Arc<Tokens>,
    stamp: u64,
}

#[derive(Default)]
struct Inner {
    entries: HashMap<CacheKey, Entry>,
    by_age: BTreeMap<u64, CacheKey>,
    clock: u64,
    bytes: usize,
}

pub struct TokenCache {
    capacity: usize,
    inner: Mutex<Inner>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CacheStats {
    pub entries: usize,
    pub bytes: usize,
}

impl TokenCache {
    pub fn new(capacity_bytes: usize) -> Self {
        TokenCache { capacity: capacity_bytes, inner: Mutex::new(Inner::default()) }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn get(&self, key: &CacheKey) -> Option<Arc<Tokens>> {
        let mut inner = self.lock();
        inner.clock += 1;
        let stamp = inner.clock;
        let entry = inner.entries.get_mut(key)?;
        let old = std::mem::replace(&mut entry.stamp, stamp);
        let tokens = entry.tokens.clone();
        inner.by_age.remove(&old);
        inner.by_age.insert(stamp, key.clone());
        Some(tokens)
    }

    /// Inserts, evicting the least recently used entries to stay within
    /// capacity. An entry larger than the whole cache is not kept.
    pub fn insert(&self, key: CacheKey, tokens: Arc<Tokens>) {
        let size = tokens.bytes();
        let mut inner = self.lock();
        if let Some(old) = inner.entries.remove(&key) {
            inner.by_age.remove(&old.stamp);
            inner.bytes -= old.tokens.bytes();
        }
        if size > self.capacity {
            return;
        }
        while inner.bytes + size > self.capacity {
            let Some((_, victim)) = inner.by_age.pop_first() else { break };
            if let Some(e) = inner.entries.remove(&victim) {
                inner.bytes -= e.tokens.bytes();
            }
        }
        inner.clock += 1;
        let stamp = inner.clock;
        inner.by_age.insert(stamp, key.clone());
        inner.entries.insert(key, Entry { tokens, stamp });
        inner.bytes += size;
    }

    /// Drops every entry of one floorplan, whatever its etag or model.
    pub fn remove_floorplan(&self, tenant: &str, building: &str, floor: &str) {
        let mut inner = self.lock();
        let doomed: Vec<CacheKey> = inner
            .entries
            .keys()
            .filter(|k| k.tenant == tenant && k.building == building && k.floor == floor)
            .cloned()
            .collect();
        for key in doomed {
            if let Some(e) = inner.entries.remove(&key) {
                inner.by_age.remove(&e.stamp);
                inner.bytes -= e.tokens.bytes();
            }
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn stats(&self) -> CacheStats {
        let inner = self.lock();
        CacheStats { entries: inner.entries.len(), bytes: inner.bytes }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(floor: &str, etag: &str) -> CacheKey {
        CacheKey { tenant: "t".into(), building: "b".into(), floor: floor.into(), etag: etag.into(), model: "m".into() }
    }

    fn tokens(n: usize) -> Arc<Tokens> {
        Arc::new(Tokens::new(n, 1, vec![0.0; n]))
    }

    #[test]
    fn evicts_least_recently_used_within_the_byte_budget() {
        let cache = TokenCache::new(40); // ten floats
        cache.insert(key("1", "a"), tokens(4));
        cache.insert(key("2", "a"), tokens(4));
        assert!(cache.get(&key("1", "a")).is_some()); // 2 is now the oldest
        cache.insert(key("3", "a"), tokens(4));
        assert!(cache.get(&key("2", "a")).is_none());
        assert!(cache.get(&key("1", "a")).is_some());
        assert!(cache.get(&key("3", "a")).is_some());
        assert_eq!(cache.stats(), CacheStats { entries: 2, bytes: 32 });
        cache.insert(key("4", "a"), tokens(11)); // larger than the cache
        assert!(cache.get(&key("4", "a")).is_none());
        assert_eq!(cache.stats().entries, 2);
    }

    #[test]
    fn replacing_and_removing_keep_the_byte_count() {
        let cache = TokenCache::new(1000);
        cache.insert(key("1", "a"), tokens(4));
        cache.insert(key("1", "a"), tokens(6));
        cache.insert(key("1", "b"), tokens(2));
        assert_eq!(cache.stats(), CacheStats { entries: 2, bytes: 32 });
        assert!(cache.get(&key("1", "c")).is_none());
        cache.remove_floorplan("t", "b", "1");
        assert_eq!(cache.stats(), CacheStats { entries: 0, bytes: 0 });
    }
}
