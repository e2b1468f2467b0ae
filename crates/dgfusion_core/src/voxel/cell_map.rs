//! The cell -> voxel maps of the sequential pass (pass 2): open-addressing hash tables
//! in a reused buffer.

use super::grid::{bits_below, DROPPED};

/// A map from cell key to voxel id and member count, built in a reused table. The
/// count lives in the key's slot, so counting a point touches only the cache line the
/// lookup fetched.
pub(super) trait CellMap: Sized {
    /// Prefetches the slots where `key` starts probing.
    fn prefetch(&self, key: u64);
    /// Counts a point of `key`. An absent key opens voxel `next` when `open`. Returns
    /// the point's place (voxel and member slot, see [`CellMap::place`]), or [`DROPPED`]
    /// when the key is absent and not opened or its voxel is full; and whether a voxel opened.
    fn add(&mut self, key: u64, next: u32, open: bool) -> (u64, bool);
    /// How [`CellMap::add`] packs a place.
    fn place(&self) -> Place;
    /// Writes the member count of voxel `id` (key `voxel_keys[id]`) to `counts[id]`;
    /// `counts` has one more entry, a sink that branch-free loops may write to.
    fn counts(self, voxel_keys: &[u64], counts: &mut [u32]);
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

/// Table slots (a power of two) for `capacity` keys and the shift that maps a hash to a slot.
fn slots_for(capacity: usize) -> (usize, u32) {
    let slots = (2 * capacity).next_power_of_two().max(16);
    (slots, 64 - slots.trailing_zeros())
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
/// with linear probing (load factor <= 1/2).
pub(super) struct PackedMap<'a> {
    slots: &'a mut [u64],
    shift: u32,
    key_shift: u32,
    /// Id and count of a slot: a slot before counting is the place of the point counted.
    place: Place,
    max_count: u64,
}

impl PackedMap<'_> {
    /// Whether keys of `key_bits`, `capacity` ids and counts up to `max_count` fit a `u64`.
    pub(super) fn fits(key_bits: u32, capacity: usize, max_count: usize) -> bool {
        key_bits + id_bits(capacity) + bits_below(max_count as u64 + 1) <= 64
    }
}

impl<'a> PackedMap<'a> {
    /// A map for up to `capacity` voxels of up to `max_count` members, in `table` (reset here).
    pub(super) fn new(table: &'a mut Vec<u64>, capacity: usize, max_count: usize) -> Self {
        let (n, shift) = slots_for(capacity);
        let (count_bits, ids) = (bits_below(max_count as u64 + 1), id_bits(capacity));
        let place = Place { id_shift: count_bits, id_mask: (1 << ids) - 1, slot_mask: (1 << count_bits) - 1 };
        PackedMap { slots: reset(table, n), shift, key_shift: count_bits + ids, place, max_count: max_count as u64 }
    }
}

impl CellMap for PackedMap<'_> {
    #[inline]
    fn prefetch(&self, key: u64) {
        prefetch_read(self.slots.as_ptr().wrapping_add(home(key, self.shift)));
    }

    /// The place of a point is its slot's value before counting it.
    #[inline(always)]
    fn add(&mut self, key: u64, next: u32, open: bool) -> (u64, bool) {
        let mask = self.slots.len() - 1;
        let mut i = home(key, self.shift);
        while self.slots[i] != EMPTY && self.slots[i] >> self.key_shift != key {
            i = (i + 1) & mask;
        }
        let new = self.slots[i] == EMPTY;
        // Selects, not branches: whether a key is new is a coin flip in a LiDAR sweep.
        let s = if new { key << self.key_shift | (next as u64) << self.place.id_shift } else { self.slots[i] };
        let kept = (!new | open) & ((s & self.place.slot_mask) < self.max_count);
        self.slots[i] = if new & !open { EMPTY } else { s + kept as u64 };
        (if kept { s } else { DROPPED }, new & open)
    }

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
        let (n, shift) = slots_for(capacity);
        WideMap { slots: reset(table, 2 * n), shift, max_count: max_count as u64 }
    }
}

impl CellMap for WideMap<'_> {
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

impl CellMap for DenseMap<'_> {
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
