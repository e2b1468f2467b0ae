//! The cell -> voxel maps of the sequential pass (pass 2): open-addressing hash tables
//! in a reused buffer, and the pass itself.

use super::grid::{bits_below, DROPPED};
use crate::simd::Isa;
#[cfg(target_arch = "x86_64")]
use crate::simd::Path;

/// How far ahead of the current point the map is prefetched.
const PREFETCH_DISTANCE: usize = 16;

/// The lookups of the sequential pass: a map from cell key to voxel id and member count.
/// The count lives in the key's slot, so counting a point touches only the cache line
/// the lookup fetched.
pub(super) trait Probe {
    /// Prefetches the slots where `key` starts probing (any `u64`: a hint, never a fault).
    fn prefetch(&self, key: u64);
    /// Counts a point of `key`. An absent key opens voxel `next` when `open`. Returns
    /// the point's place (voxel and member slot, see [`CellMap::place`]), or [`DROPPED`]
    /// when the key is absent and not opened or its voxel is full; and whether a voxel opened.
    fn add(&mut self, key: u64, next: u32, open: bool) -> (u64, bool);
}

/// A [`Probe`] built in a reused table, with the pass over it and its counts.
pub(super) trait CellMap: Probe + Sized {
    /// How [`Probe::add`] packs a place.
    fn place(&self) -> Place;
    /// Writes the member count of voxel `id` (key `voxel_keys[id]`) to `counts[id]`;
    /// `counts` has one more entry, a sink that branch-free loops may write to.
    fn counts(self, voxel_keys: &[u64], counts: &mut [u32]);

    /// The sequential pass on the path of `S` ([`assign_loop`] unless a map has a faster one).
    #[inline(always)]
    fn assign<S: Isa>(&mut self, _: S, keys: &mut [u64], voxel_keys: &mut [u64], max_voxels: usize) -> usize {
        assign_loop(self, keys, voxel_keys, max_voxels)
    }
}

/// The sequential pass: input order defines voxel ids and member order. Turns each key
/// of `keys` into the point's place (or [`DROPPED`]) and writes the voxels' keys in order
/// of first point to `voxel_keys` (at least `max_voxels + 1` long); returns the number of
/// voxels.
///
/// Until `max_voxels` voxels exist every new cell opens one; after that, points only join
/// voxels that exist. The two phases pass `open` as a constant, so the inlined
/// [`Probe::add`] loses the selects of the other phase.
#[inline(always)]
pub(super) fn assign_loop<M: Probe>(map: &mut M, keys: &mut [u64], voxel_keys: &mut [u64], max_voxels: usize) -> usize {
    let voxel_keys = &mut voxel_keys[..max_voxels + 1];
    let (n, mut i, mut num_voxels) = (keys.len(), 0, 0);
    // The map slots of the key `PREFETCH_DISTANCE` ahead are fetched: a dropped key
    // prefetches some slot too, which is harmless and cheaper than testing for it.
    let ahead = n.saturating_sub(PREFETCH_DISTANCE);
    while i < n && num_voxels < max_voxels {
        if i < ahead {
            map.prefetch(keys[i + PREFETCH_DISTANCE]);
        }
        let key = keys[i];
        if key != DROPPED {
            let (placed, opened) = map.add(key, num_voxels as u32, true);
            keys[i] = placed;
            // Written whether or not the voxel opened (a store, not a branch): the
            // next voxel overwrites a key that opened none.
            voxel_keys[num_voxels] = key;
            num_voxels += opened as usize;
        }
        i += 1;
    }
    for key in &mut keys[i..] {
        if *key != DROPPED {
            *key = map.add(*key, num_voxels as u32, false).0;
        }
    }
    num_voxels
}

/// A point's voxel `(place >> id_shift) & id_mask` and member slot `place & slot_mask`.
#[derive(Clone, Copy)]
pub(super) struct Place {
    id_shift: u32,
    id_mask: u64,
    slot_mask: u64,
}

impl Place {
    #[inline(always)]
    pub(super) fn split(self, place: u64) -> (usize, usize) {
        (((place >> self.id_shift) & self.id_mask) as usize, (place & self.slot_mask) as usize)
    }
}

/// Table slots (a power of two) for `capacity` keys (load factor <= 1/2).
fn slots_for(capacity: usize) -> usize {
    (2 * capacity).next_power_of_two().max(16)
}

/// The shift of [`home`] onto `homes` (a power of two) slots or buckets.
fn home_shift(homes: usize) -> u32 {
    64 - homes.trailing_zeros()
}

#[inline]
fn home(key: u64, shift: u32) -> usize {
    (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> shift) as usize
}

#[inline]
fn prefetch_read<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is a hint; it never faults, whatever the address.
    unsafe {
        std::arch::x86_64::_mm_prefetch(p as *const i8, std::arch::x86_64::_MM_HINT_T0)
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

const EMPTY: u64 = u64::MAX;

/// Bits of a voxel id below `capacity` that keep the all-ones id free (so no slot is [`EMPTY`]).
fn id_bits(capacity: usize) -> u32 {
    bits_below(capacity as u64 + 1)
}

fn reset(table: &mut Vec<u64>, len: usize) -> &mut [u64] {
    table.clear();
    table.resize(len, EMPTY);
    table
}

/// Key, id and count in one `u64`, `key << (id_bits + count_bits) | id << count_bits | count`,
/// in buckets of [`BUCKET`] slots (one cache line) probed bucket after bucket, the
/// first slot that holds the key or is empty being the key's (load factor <= 1/2: 2 %
/// of lookups go past their first bucket). On the x86 vector paths a bucket is compared
/// at once and the pass runs in one function compiled for them: on a 300,000-point
/// LiDAR sweep (Zen 2) 2.5-2.7 ms instead of the 3.0-3.3 ms of slot-by-slot linear
/// probing, whose probe lengths and selects the compiler turned into branches.
pub(super) struct PackedMap<'a> {
    slots: &'a mut [u64],
    shift: u32,
    key_shift: u32,
    /// Id and count of a slot: a slot before counting is the place of the point counted.
    place: Place,
    max_count: u64,
}

/// Slots of a [`PackedMap`] bucket: 64 bytes.
const BUCKET: usize = 8;

impl PackedMap<'_> {
    /// Whether keys of `key_bits`, `capacity` ids and counts up to `max_count` fit a `u64`.
    pub(super) fn fits(key_bits: u32, capacity: usize, max_count: usize) -> bool {
        key_bits + id_bits(capacity) + bits_below(max_count as u64 + 1) <= 64
    }
}

impl<'a> PackedMap<'a> {
    /// A map for up to `capacity` voxels of up to `max_count` members, in `table` (reset here).
    pub(super) fn new(table: &'a mut Vec<u64>, capacity: usize, max_count: usize) -> Self {
        let n = slots_for(capacity);
        let (count_bits, ids) = (bits_below(max_count as u64 + 1), id_bits(capacity));
        let place = Place { id_shift: count_bits, id_mask: (1 << ids) - 1, slot_mask: (1 << count_bits) - 1 };
        // Buckets start on cache lines.
        let table = reset(table, n + BUCKET - 1);
        let start = table.as_ptr().align_offset(64).min(BUCKET - 1);
        PackedMap {
            slots: &mut table[start..start + n],
            shift: home_shift(n / BUCKET),
            key_shift: count_bits + ids,
            place,
            max_count: max_count as u64,
        }
    }

    /// The slot of `key`, or the empty slot where it goes, slot by slot.
    #[inline(always)]
    fn find(&self, key: u64) -> usize {
        let mask = self.slots.len() / BUCKET - 1;
        let mut b = home(key, self.shift);
        loop {
            let bucket = &self.slots[b * BUCKET..][..BUCKET];
            if let Some(j) = bucket.iter().position(|&s| s == EMPTY || s >> self.key_shift == key) {
                return b * BUCKET + j;
            }
            b = (b + 1) & mask;
        }
    }

    /// [`PackedMap::find`] with a bucket compared in vector lanes.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,bmi2")]
    #[inline]
    fn find_avx2(&self, key: u64) -> usize {
        use std::arch::x86_64::*;
        let mask = self.slots.len() / BUCKET - 1;
        let (k, empty) = (_mm256_set1_epi64x(key as i64), _mm256_set1_epi64x(-1));
        let shift = _mm_cvtsi32_si128(self.key_shift as i32);
        let mut b = home(key, self.shift);
        loop {
            let bucket: &[u64; BUCKET] = self.slots[b * BUCKET..][..BUCKET].try_into().unwrap();
            let hits = |half: &[u64]| {
                // SAFETY: `half` is 4 values; the load needs no alignment.
                let v = unsafe { _mm256_loadu_si256(half.as_ptr() as *const __m256i) };
                let hit = _mm256_or_si256(_mm256_cmpeq_epi64(_mm256_srl_epi64(v, shift), k), _mm256_cmpeq_epi64(v, empty));
                _mm256_movemask_pd(_mm256_castsi256_pd(hit)) as u32
            };
            let hit = hits(&bucket[..4]) | hits(&bucket[4..]) << 4;
            if hit != 0 {
                return b * BUCKET + hit.trailing_zeros() as usize;
            }
            b = (b + 1) & mask;
        }
    }

    /// Counts a point of `key` in slot `i` (its [`PackedMap::find`]), as [`CellMap::add`].
    /// Masks, not `if` selects, which the compiler turns into branches here.
    #[inline(always)]
    fn count_at(&mut self, i: usize, key: u64, next: u32, open: bool) -> (u64, bool) {
        let old = self.slots[i];
        let new = old == EMPTY;
        let fresh = key << self.key_shift | (next as u64) << self.place.id_shift;
        let s = (fresh & ones(new)) | (old & !ones(new));
        let kept = (!new | open) & ((s & self.place.slot_mask) < self.max_count);
        self.slots[i] = (s + kept as u64) | ones(new & !open);
        (s | ones(!kept), new & open)
    }
}

/// All ones when `b`, else zero.
#[inline(always)]
fn ones(b: bool) -> u64 {
    0u64.wrapping_sub(b as u64)
}

impl Probe for PackedMap<'_> {
    #[inline]
    fn prefetch(&self, key: u64) {
        prefetch_read(self.slots.as_ptr().wrapping_add(home(key, self.shift) * BUCKET));
    }

    /// The place of a point is its slot's value before counting it.
    #[inline(always)]
    fn add(&mut self, key: u64, next: u32, open: bool) -> (u64, bool) {
        self.count_at(self.find(key), key, next, open)
    }
}

impl CellMap for PackedMap<'_> {
    fn place(&self) -> Place {
        self.place
    }

    /// One scan of the table, without branches: empty slots write to the sink (half the
    /// slots are empty, in no predictable order).
    fn counts(self, _: &[u64], counts: &mut [u32]) {
        let sink = counts.len() - 1;
        for &s in self.slots.iter() {
            let (id, count) = self.place.split(s);
            counts[if s == EMPTY { sink } else { id }] = count as u32;
        }
    }

    #[inline(always)]
    fn assign<S: Isa>(&mut self, _: S, keys: &mut [u64], voxel_keys: &mut [u64], max_voxels: usize) -> usize {
        match S::PATH {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a value of `S` proves the CPU runs its path (see `simd::Isa`).
            Path::Avx2 | Path::Avx512 => unsafe { assign_avx2(self, keys, voxel_keys, max_voxels) },
            _ => assign_loop(self, keys, voxel_keys, max_voxels),
        }
    }
}

/// [`assign_loop`] with the vector bucket compare, all in one function for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi2")]
fn assign_avx2(map: &mut PackedMap<'_>, keys: &mut [u64], voxel_keys: &mut [u64], max_voxels: usize) -> usize {
    /// [`PackedMap`] probed with [`PackedMap::find_avx2`]; made only here, where the CPU has AVX2.
    struct Avx2Probe<'m, 'a>(&'m mut PackedMap<'a>);
    impl Probe for Avx2Probe<'_, '_> {
        #[inline(always)]
        fn prefetch(&self, key: u64) {
            self.0.prefetch(key)
        }
        #[inline(always)]
        fn add(&mut self, key: u64, next: u32, open: bool) -> (u64, bool) {
            // SAFETY: an `Avx2Probe` exists only inside `assign_avx2`, which needs AVX2.
            let i = unsafe { self.0.find_avx2(key) };
            self.0.count_at(i, key, next, open)
        }
    }
    assign_loop(&mut Avx2Probe(map), keys, voxel_keys, max_voxels)
}

/// Any widths: a slot pair `[key, id << 32 | count]` per entry, linear probing (load
/// factor <= 1/2).
pub(super) struct WideMap<'a> {
    slots: &'a mut [u64],
    shift: u32,
    max_count: u64,
}

impl<'a> WideMap<'a> {
    /// A map for up to `capacity` voxels of up to `max_count` members, in `table` (reset here).
    pub(super) fn new(table: &'a mut Vec<u64>, capacity: usize, max_count: usize) -> Self {
        let n = slots_for(capacity);
        WideMap { slots: reset(table, 2 * n), shift: home_shift(n), max_count: max_count as u64 }
    }
}

impl Probe for WideMap<'_> {
    #[inline]
    fn prefetch(&self, key: u64) {
        prefetch_read(self.slots.as_ptr().wrapping_add(2 * home(key, self.shift)));
    }

    fn add(&mut self, key: u64, next: u32, open: bool) -> (u64, bool) {
        let mask = self.slots.len() / 2 - 1;
        let mut i = home(key, self.shift);
        while self.slots[2 * i] != key && self.slots[2 * i] != EMPTY {
            i = (i + 1) & mask;
        }
        let opened = self.slots[2 * i] == EMPTY;
        if opened {
            if !open {
                return (DROPPED, false);
            }
            self.slots[2 * i..2 * i + 2].copy_from_slice(&[key, (next as u64) << 32]);
        }
        let v = &mut self.slots[2 * i + 1];
        if *v & 0xFFFF_FFFF >= self.max_count {
            return (DROPPED, opened);
        }
        *v += 1;
        (*v - 1, opened)
    }
}

impl CellMap for WideMap<'_> {
    fn place(&self) -> Place {
        Place { id_shift: 32, id_mask: u32::MAX as u64, slot_mask: u32::MAX as u64 }
    }

    fn counts(self, _: &[u64], counts: &mut [u32]) {
        let sink = counts.len() - 1;
        for pair in self.slots.chunks_exact(2) {
            let (id, count) = self.place().split(pair[1]);
            counts[if pair[0] == EMPTY { sink } else { id }] = count as u32;
        }
    }
}

/// A slot per possible key (grids of few cells, such as pillars): `id << count_bits |
/// count` in a `u32`, no hashing and no probing. The table is all [`DENSE_EMPTY`]
/// between calls: [`CellMap::counts`] empties the slots it used, so a call costs its
/// points, not the size of the grid.
pub(super) struct DenseMap<'a> {
    slots: &'a mut [u32],
    place: Place,
    max_count: u32,
}

const DENSE_EMPTY: u32 = u32::MAX;

/// Cell keys of at most this many bits get a [`DenseMap`] (a table of up to 8 MB).
const DENSE_KEY_BITS: u32 = 21;

impl DenseMap<'_> {
    /// Whether a grid of `key_bits` keys, `capacity` ids and counts up to `max_count` take a dense map.
    pub(super) fn fits(key_bits: u32, capacity: usize, max_count: usize) -> bool {
        key_bits <= DENSE_KEY_BITS && id_bits(capacity) + bits_below(max_count as u64 + 1) <= 32
    }

    /// The map over `table`, grown (with empty slots) to hold every key of `key_bits` bits.
    pub(super) fn over(table: &mut Vec<u32>, key_bits: u32, capacity: usize, max_count: usize) -> DenseMap<'_> {
        let len = 1usize << key_bits;
        if table.len() < len {
            table.resize(len, DENSE_EMPTY);
        }
        let (count_bits, ids) = (bits_below(max_count as u64 + 1), id_bits(capacity));
        let place = Place { id_shift: count_bits, id_mask: (1 << ids) - 1, slot_mask: (1 << count_bits) - 1 };
        DenseMap { slots: &mut table[..len], place, max_count: max_count as u32 }
    }
}

impl Probe for DenseMap<'_> {
    #[inline]
    fn prefetch(&self, key: u64) {
        prefetch_read(self.slots.as_ptr().wrapping_add(key as usize));
    }

    /// `key` must be a key of the grid (`< 2^key_bits`).
    #[inline(always)]
    fn add(&mut self, key: u64, next: u32, open: bool) -> (u64, bool) {
        let slot = &mut self.slots[key as usize];
        let new = *slot == DENSE_EMPTY;
        let s = if new { next << self.place.id_shift } else { *slot };
        let kept = (!new | open) & ((s as u64 & self.place.slot_mask) < self.max_count as u64);
        *slot = if new & !open { DENSE_EMPTY } else { s + kept as u32 };
        (if kept { s as u64 } else { DROPPED }, new & open)
    }
}

impl CellMap for DenseMap<'_> {
    fn place(&self) -> Place {
        self.place
    }

    /// Also empties the slots of `voxel_keys` for the next call.
    fn counts(self, voxel_keys: &[u64], counts: &mut [u32]) {
        for (count, &key) in counts.iter_mut().zip(voxel_keys) {
            let slot = &mut self.slots[key as usize];
            *count = (*slot as u64 & self.place.slot_mask) as u32;
            *slot = DENSE_EMPTY;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic `u64`s (a 64-bit LCG).
    struct Lcg(u64);

    impl Lcg {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            self.0 >> 11
        }
    }

    #[test]
    fn bucket_probes_find_the_first_match_or_empty_slot() {
        // Tables of 2-8 buckets filled at random (full buckets included, one empty slot
        // left): the slot of a key is the first one from its home bucket on, wrapping
        // around the table, that holds the key or is empty.
        let mut rng = Lcg(5);
        for capacity in [8, 16, 32] {
            let mut table = Vec::new();
            for fill in [0.3, 0.7, 0.95] {
                let map = PackedMap::new(&mut table, capacity, 3);
                let n = map.slots.len();
                let key_of = |s: u64, map: &PackedMap| s >> map.key_shift;
                for i in 0..n {
                    if (rng.next() % 1000) as f64 / 1000.0 < fill {
                        map.slots[i] = (rng.next() % 64) << map.key_shift | (i as u64) << map.place.id_shift;
                    }
                }
                map.slots[(rng.next() as usize) % n] = EMPTY;
                for _ in 0..500 {
                    let key = rng.next() % 80;
                    let start = home(key, map.shift) * BUCKET;
                    let want =
                        (0..n).map(|j| (start + j) % n).find(|&i| map.slots[i] == EMPTY || key_of(map.slots[i], &map) == key).unwrap();
                    assert_eq!(map.find(key), want, "capacity {capacity}, fill {fill}, key {key}");
                    #[cfg(target_arch = "x86_64")]
                    if Path::Avx2.is_available() {
                        // SAFETY: the CPU has AVX2 (checked).
                        assert_eq!(unsafe { map.find_avx2(key) }, want, "capacity {capacity}, fill {fill}, key {key}");
                    }
                }
            }
        }
    }
}
