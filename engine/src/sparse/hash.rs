//! GPU hash table over voxel coordinates at one tensor stride
//! (shaders/sparse_hash.glsl, shaders/sparse_hash_insert.comp).
//!
//! Open addressing with linear probing; a slot is two u32 words (key, row),
//! the key being the stride-1 linear index `(x·Y + y)·Z + z` of the
//! coordinate in the budget's grid (so one u32, no 64-bit integers, fit for
//! mobile GPUs), hashed with the murmur3 finaliser. Probe sequences are at
//! most [`MAX_PROBES`] long; an insert that finds no slot within them
//! increments an overflow counter that the owner reports as
//! [`crate::Error::Budget`] after the submit: a key is never dropped silently.

use super::{check_coords, Coord, Recorder, Rows, NONE};
use crate::error::{Error, Result};
use crate::ops::{pipeline, registry};
use crate::vk::{Context, DType, Tensor};
use std::sync::Arc;

/// Longest probe sequence (mirrors `SP_MAX_PROBES`).
pub const MAX_PROBES: usize = 512;

/// The free-slot key (mirrors `SP_EMPTY`).
pub const EMPTY: u32 = u32::MAX;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct InsertPush {
    pub dims: [u32; 3],
    pub mask: u32,
    pub count_index: u32,
    pub st_overflow: u32,
    pub st_invalid: u32,
    pub st_duplicate: u32,
}
const _: () = assert!(std::mem::size_of::<InsertPush>() == 32);

/// Integer op: exact.
pub const TOLERANCE: f64 = 0.0;

/// Where an insert reports its problems (indices into a u32 status tensor).
#[derive(Clone, Copy, Debug)]
pub struct InsertStatus {
    pub overflow: u32,
    pub invalid: u32,
    pub duplicate: u32,
}

/// A table of `slots` slots (a power of two) for coordinates in `[0, dims)`.
pub struct HashTable {
    pub table: Tensor,
    pub slots: usize,
    pub dims: [u32; 3],
}

impl HashTable {
    pub fn new(ctx: &Arc<Context>, name: &str, slots: usize, dims: [u32; 3]) -> Result<HashTable> {
        if !slots.is_power_of_two() || slots < 2 {
            return Err(Error::invalid(
                name,
                format!("{slots} hash slots: not a power of two ≥ 2"),
            ));
        }
        let table = Tensor::new(ctx, name, &[2 * slots], DType::U32)?;
        Ok(HashTable { table, slots, dims })
    }

    pub fn mask(&self) -> u32 {
        (self.slots - 1) as u32
    }

    /// Records the reset of every slot to empty.
    pub fn record_clear(&self, r: &mut Recorder<'_>, name: &str) -> Result<()> {
        r.fill(name, &self.table, EMPTY)
    }

    /// Records the insertion of `rows` of `coords` (`[≥ cap, 4]` i32),
    /// validating them against the grid.
    pub fn record_insert(
        &self,
        r: &mut Recorder<'_>,
        name: &str,
        coords: &Tensor,
        rows: Rows<'_>,
        status: &Tensor,
        st: InsertStatus,
    ) -> Result<()> {
        let (count, count_index) = (rows.count, rows.index);
        check_coords(coords, rows.cap as usize)?;
        let p = pipeline::<InsertPush>(&r.ctx, &registry::SPARSE_HASH_INSERT, &[])?;
        r.dispatch_rows(
            name,
            &p,
            rows,
            &[
                ("C", count.into()),
                ("P", coords.into()),
                ("T", (&self.table).into()),
                ("S", status.into()),
            ],
            &InsertPush {
                dims: self.dims,
                mask: self.mask(),
                count_index,
                st_overflow: st.overflow,
                st_invalid: st.invalid,
                st_duplicate: st.duplicate,
            },
        )?;
        Ok(())
    }
}

/// CPU twin of `sp_hash` (murmur3 fmix32).
pub fn hash(mut k: u32) -> u32 {
    k ^= k >> 16;
    k = k.wrapping_mul(0x85eb_ca6b);
    k ^= k >> 13;
    k = k.wrapping_mul(0xc2b2_ae35);
    k ^= k >> 16;
    k
}

/// CPU twin of `sp_key`: the stride-1 linear index (x-major, z fastest).
pub fn key(c: Coord, dims: [u32; 3]) -> u32 {
    (c[0] as u32 * dims[1] + c[1] as u32) * dims[2] + c[2] as u32
}

/// CPU twin of `sp_inside`.
pub fn inside(c: Coord, dims: [u32; 3]) -> bool {
    c.iter().zip(dims).all(|(&v, d)| v >= 0 && (v as u32) < d)
}

/// What an insert did (CPU twin of `SP_INSERTED` / `SP_DUPLICATE` / `SP_OVERFLOW`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Inserted {
    New,
    Duplicate,
    Overflow,
}

/// CPU twin of the table: the same slot layout and probing, sequential.
/// (On the GPU, colliding inserts race for slots, so slot positions may
/// differ; what lookups return does not.)
pub struct CpuTable {
    pub words: Vec<u32>,
    pub mask: u32,
}

impl CpuTable {
    pub fn new(slots: usize) -> CpuTable {
        CpuTable {
            words: vec![EMPTY; 2 * slots],
            mask: (slots - 1) as u32,
        }
    }

    /// A table downloaded from the GPU.
    pub fn from_words(words: Vec<u32>) -> CpuTable {
        let mask = (words.len() / 2).saturating_sub(1) as u32;
        CpuTable { words, mask }
    }

    fn probes(&self) -> usize {
        (self.mask as usize + 1).min(MAX_PROBES)
    }

    pub fn insert(&mut self, key: u32, value: u32) -> Inserted {
        let mut s = hash(key) & self.mask;
        for _ in 0..self.probes() {
            let k = self.words[2 * s as usize];
            if k == EMPTY {
                self.words[2 * s as usize] = key;
                self.words[2 * s as usize + 1] = value;
                return Inserted::New;
            }
            if k == key {
                return Inserted::Duplicate;
            }
            s = (s + 1) & self.mask;
        }
        Inserted::Overflow
    }

    pub fn lookup(&self, key: u32) -> u32 {
        let mut s = hash(key) & self.mask;
        for _ in 0..self.probes() {
            let k = self.words[2 * s as usize];
            if k == key {
                return self.words[2 * s as usize + 1];
            }
            if k == EMPTY {
                return NONE;
            }
            s = (s + 1) & self.mask;
        }
        NONE
    }

    /// Number of occupied slots.
    pub fn len(&self) -> usize {
        self.words.chunks(2).filter(|s| s[0] != EMPTY).count()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
