//! Token cache lookups on the request path: a hit among many floorplans
//! (the common case, one per frame), a miss, and a replacing insert.

use std::sync::Arc;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use floorloc::engine::Tokens;
use floorloc::floorplans::cache::{CacheKey, TokenCache};

fn key(i: usize, etag: &str) -> CacheKey {
    CacheKey {
        tenant: "default".into(),
        building: format!("building-{}", i / 8),
        floor: format!("{}", i % 8),
        // A sha256 in hex, as the service uses.
        etag: format!("{etag}{:0>60}", i),
        model: "sloft-tiny@0.1.0".into(),
    }
}

fn bench(c: &mut Criterion) {
    // Tiny bundle tokens: 2304 x 96 floats (884 KiB) per floorplan.
    let tokens = Arc::new(Tokens::new(2304, 96, vec![0.0; 2304 * 96]));
    let mut g = c.benchmark_group("token_cache");
    for floors in [10usize, 1000] {
        let cache = TokenCache::new(floors * tokens.bytes() + 1);
        for i in 0..floors {
            cache.insert(key(i, "abcd"), tokens.clone());
        }
        let hit = key(floors / 2, "abcd");
        let miss = key(floors / 2, "ffff");
        g.bench_with_input(BenchmarkId::new("get_hit", floors), &hit, |b, k| b.iter(|| cache.get(k)));
        g.bench_with_input(BenchmarkId::new("get_miss", floors), &miss, |b, k| b.iter(|| cache.get(k)));
        g.bench_with_input(BenchmarkId::new("insert_replace", floors), &hit, |b, k| {
            b.iter(|| cache.insert(k.clone(), tokens.clone()))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
