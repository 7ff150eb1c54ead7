//! Test harness: every GPU test runs on a context with the validation layer
//! (and synchronization validation) on; any message fails the test.

use cvrecon_engine::vk::{Context, ContextOptions, StorageMode, ValidationLog};
use rand::{Rng, SeedableRng};
use std::sync::Arc;

pub struct Gpu {
    pub ctx: Arc<Context>,
    log: Arc<ValidationLog>,
}

pub fn options(storage: StorageMode) -> ContextOptions {
    let mut o = ContextOptions::from_env();
    o.validation = true;
    o.sync_validation = true;
    o.storage = storage;
    o
}

impl Gpu {
    pub fn new() -> Gpu {
        Self::with_storage(StorageMode::F16)
    }

    pub fn with_storage(storage: StorageMode) -> Gpu {
        let ctx = match Context::new(&options(storage)) {
            Ok(c) => c,
            Err(e) => panic!("creating the test context: {e}"),
        };
        let log = ctx.validation_log();
        Gpu { ctx, log }
    }
}

impl Drop for Gpu {
    fn drop(&mut self) {
        let msgs = self.log.take();
        if !msgs.is_empty() && !std::thread::panicking() {
            panic!("{} validation message(s):\n{}", msgs.len(), msgs.join("\n"));
        }
    }
}

pub fn rng(seed: u64) -> rand::rngs::StdRng {
    rand::rngs::StdRng::seed_from_u64(seed)
}

pub fn random_vec(rng: &mut impl Rng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

/// Asserts relative errors and prints them (the figures go in closing notes).
pub fn check_close(what: &str, got: &[f32], want: &[f32], max_tol: f64, mean_tol: f64) {
    let (max, mean) = cvrecon_engine::ops::rel_error(got, want);
    println!("{what}: max abs / rms = {max:.3e}, mean abs / rms = {mean:.3e} (tol {max_tol:.1e} / {mean_tol:.1e}, n = {})", want.len());
    assert!(
        max <= max_tol && mean <= mean_tol,
        "{what}: max {max:.3e} (tol {max_tol:.1e}), mean {mean:.3e} (tol {mean_tol:.1e})"
    );
}
