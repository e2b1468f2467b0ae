//! Pass 4: the voxel buffer written from the member rows, in cache-sized blocks
//! streamed to memory.

use std::mem::MaybeUninit;

use super::grid::VoxelGrid;
use super::Scratch;
use crate::simd::{self, Isa, Kernel, Path, Site};

/// Voxels per parallel job of the fill, and output floats assembled at once (a block
/// stays in L1 while its rows are copied in).
pub(super) const FILL_CHUNK: usize = 2048;
const BLOCK_FLOATS: usize = 4096;

/// Voxels `ends.len() - 1` into `block` (`stride` values each): voxel `j` is the member
/// rows `rows[ends[j] * f..ends[j + 1] * f]`, then zeros; `rows` has `stride` values
/// after the last voxel's rows.
struct Assemble<'a> {
    block: &'a mut [f32],
    stride: usize,
    ends: &'a [u32],
    rows: &'a [f32],
    f: usize,
}

impl Kernel for Assemble<'_> {
    type Output = ();
    const SITE: Site = Site::VoxelFill;

    #[inline(always)]
    fn run<S: Isa>(self, _: S) {
        let Assemble { block, stride, ends, rows, f } = self;
        // Per voxel: where its rows start, and how many values they are.
        let spans = || ends.windows(2).map(|e| (e[0] as usize * f, (e[1] - e[0]) as usize * f));
        match S::PATH {
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 | Path::Avx512 if stride >= 8 => {
                for (voxel, (a, len)) in block.chunks_exact_mut(stride).zip(spans()) {
                    // SAFETY: a value of `S` proves the CPU runs its path (see `simd::Isa`).
                    unsafe { put_voxel_avx2(voxel, &rows[a..a + stride], len) };
                }
            }
            _ => {
                block.fill(0.0);
                for (voxel, (a, len)) in block.chunks_exact_mut(stride).zip(spans()) {
                    voxel[..len].copy_from_slice(&rows[a..a + len]);
                }
            }
        }
    }
}

/// `voxel` = `src[..len]`, then zeros, for `src.len() == voxel.len() >= 8`: 8 lanes at a
/// time, each masked by `lane < len` (the last 8 overlap the ones before), so no branch
/// depends on `len`. A copy of `len` values (a `memcpy` call of a different length every
/// voxel) into a zeroed block made the fill about a tenth slower on a LiDAR sweep.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn put_voxel_avx2(voxel: &mut [f32], src: &[f32], len: usize) {
    use std::arch::x86_64::*;
    let n = voxel.len();
    assert!(n >= 8 && src.len() == n);
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let len = _mm256_set1_epi32(len as i32);
    let mut put = |k: usize| {
        let keep = _mm256_cmpgt_epi32(len, _mm256_add_epi32(lanes, _mm256_set1_epi32(k as i32)));
        // SAFETY: k + 8 <= n, the length of both slices.
        unsafe {
            let x = _mm256_loadu_ps(src.as_ptr().add(k));
            _mm256_storeu_ps(voxel.as_mut_ptr().add(k), _mm256_and_ps(x, _mm256_castsi256_ps(keep)));
        }
    };
    let mut k = 0;
    while k + 8 <= n {
        put(k);
        k += 8;
    }
    if k < n {
        put(n - 8);
    }
}

/// Floats of a cache line.
const LINE: usize = 16;

/// Copies `src` to `dst`, whole cache lines with non-temporal stores: the output is
/// written once and read much later, so fetching its lines first (as ordinary stores
/// do) would double the memory traffic of the fill. The partial lines at either end
/// get ordinary stores, so a line is never split between the two kinds (a partly
/// written write-combining line goes to memory piecemeal).
fn stream_copy(dst: &mut [MaybeUninit<f32>], src: &[f32]) {
    let head = dst.as_ptr().align_offset(LINE * 4).min(dst.len());
    let (a, rest) = dst.split_at_mut(head);
    for (d, &x) in a.iter_mut().zip(src) {
        d.write(x);
    }
    let mut lines = rest.chunks_exact_mut(LINE);
    let mut from = src[head..].chunks_exact(LINE);
    for (d, x) in (&mut lines).zip(&mut from) {
        stream_line(d, x);
    }
    for (d, &x) in lines.into_remainder().iter_mut().zip(from.remainder()) {
        d.write(x);
    }
}

/// Writes one 64-byte aligned line without reading it first.
#[inline(always)]
fn stream_line(dst: &mut [MaybeUninit<f32>], src: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    for k in (0..LINE).step_by(4) {
        use std::arch::x86_64::{_mm_loadu_ps, _mm_stream_ps};
        // SAFETY: `dst` is a 64-byte aligned line of 16 floats; SSE2 is part of x86_64.
        unsafe { _mm_stream_ps(dst.as_mut_ptr().add(k) as *mut f32, _mm_loadu_ps(src.as_ptr().add(k))) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    for (d, &x) in dst.iter_mut().zip(src) {
        d.write(x);
    }
}

/// Orders the non-temporal stores of [`stream_copy`] before later reads of the output.
fn stream_fence() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE is part of x86_64.
    unsafe {
        std::arch::x86_64::_mm_sfence()
    };
}

/// Writes voxels `v0..v0 + cells.len() / 3` into `dst` (`stride` values each: the
/// member rows, then zeros) and their cells. Blocks start on cache lines of `dst`; a
/// voxel across a block boundary is assembled for both blocks.
pub(super) fn fill_chunk(
    path: Path,
    dst: &mut [MaybeUninit<f32>],
    cells: &mut [i32],
    v0: usize,
    s: &Scratch,
    num_features: usize,
    grid: &VoxelGrid,
) {
    let f = num_features;
    let count = cells.len() / 3;
    let stride = dst.len() / count;
    // At least two voxels a block, so a voxel is assembled at most twice however long.
    let block_len = BLOCK_FLOATS.max(2 * stride).next_multiple_of(LINE);
    let mut block = vec![0f32; block_len + LINE + 2 * stride];
    let mut lo = 0;
    while lo < dst.len() {
        // The first block ends on a line boundary of `dst`, later ones are whole lines.
        let hi = if lo == 0 { dst.as_ptr().align_offset(LINE * 4) + block_len } else { lo + block_len }.min(dst.len());
        let (first, last) = (lo / stride, hi.div_ceil(stride));
        let block = &mut block[..(last - first) * stride];
        simd::dispatch(path, Assemble { block, stride, ends: &s.offsets[v0 + first..=v0 + last], rows: &s.rows, f });
        stream_copy(&mut dst[lo..hi], &block[lo - first * stride..hi - first * stride]);
        lo = hi;
    }
    stream_fence();
    for (j, cell) in cells.chunks_exact_mut(3).enumerate() {
        cell.copy_from_slice(&grid.cell_of_key(s.voxel_keys[v0 + j]));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn masked_voxel_copy_is_rows_then_zeros() {
        if !Path::Avx2.is_available() {
            return;
        }
        // Voxels of 8-40 values (a whole number of 8 lanes, and the overlapping last 8),
        // every length of rows, NaN and -0.0 kept bit for bit.
        for n in 8..=40 {
            let src: Vec<f32> = (0..n)
                .map(|i| {
                    if i % 7 == 3 {
                        f32::NAN
                    } else if i % 5 == 1 {
                        -0.0
                    } else {
                        i as f32 + 0.25
                    }
                })
                .collect();
            for len in 0..=n {
                let mut voxel = vec![-1.0f32; n];
                // SAFETY: the CPU has AVX2 (checked above).
                unsafe { put_voxel_avx2(&mut voxel, &src, len) };
                let want: Vec<u32> = (0..n).map(|k| if k < len { src[k].to_bits() } else { 0 }).collect();
                assert_eq!(voxel.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), want, "{n} values, {len} of rows");
            }
        }
    }

    #[test]
    fn stream_copy_any_alignment() {
        let src: Vec<f32> = (0..40).map(|i| i as f32 + 0.5).collect();
        for offset in 0..4 {
            for len in 0..src.len() {
                let mut dst = [MaybeUninit::new(-1.0f32); 48];
                stream_copy(&mut dst[offset..offset + len], &src[..len]);
                stream_fence();
                let got: Vec<f32> = dst.iter().map(|d| unsafe { d.assume_init() }).collect();
                assert_eq!(&got[offset..offset + len], &src[..len]);
                assert!(got[..offset].iter().chain(&got[offset + len..]).all(|&x| x == -1.0));
            }
        }
    }
}
