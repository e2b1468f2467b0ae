//! Stage 2's argmax of dot products: register tiles of query x reference rows.

use rayon::prelude::*;

use crate::simd::{self, Isa, Kernel, Path, Site};
use crate::threads;

/// Logical SIMD width of the dot products: element `d` of a row goes to lane `d % LANES`.
pub const LANES: usize = 16;
/// Query rows per register tile, on the portable and AVX-512 paths.
const TILE_Q: usize = 4;
/// Query rows per register tile on AVX2: with [`PASS_R`] reference rows, 12 accumulators
/// a pass, enough independent multiply-adds to cover their latency (5 cycles, two a cycle
/// on Zen 2); with 4 rows (8 accumulators) the tile ran at 34 GMAC/s, with 6 at 39. (The
/// portable path, on SSE2's 16 registers, was 13 % slower with 6.)
const TILE_Q_AVX2: usize = 6;
/// Reference rows per register tile.
const TILE_R: usize = 4;
/// Bytes of reference rows per L1 block of [`most_similar`].
const BLOCK_BYTES: usize = 24 << 10;
/// Query tiles per job of [`most_similar`].
const CHUNK_TILES: usize = 32;
/// Above this many multiply-adds the queries are split across threads.
const PARALLEL_WORK: usize = 1 << 22;

/// Query rows per register tile of `path`.
fn query_tile(path: Path) -> usize {
    match path {
        Path::Avx2 => TILE_Q_AVX2,
        _ => TILE_Q,
    }
}

/// `(t, dot)` per query: the first `t` maximising `<features[queries[q]], features[refs[t]]>`.
///
/// `refs` must not be empty. Dot products follow [`dot_lanes`]; NaN (from `inf - inf`)
/// never wins over a number.
pub fn most_similar(features: &[f32], width: usize, queries: &[usize], refs: &[usize]) -> Vec<(usize, f32)> {
    most_similar_on(simd::path(), features, width, queries, refs)
}

/// [`most_similar`] on `path`.
pub(super) fn most_similar_on(path: Path, features: &[f32], width: usize, queries: &[usize], refs: &[usize]) -> Vec<(usize, f32)> {
    let parallel = queries.len() * refs.len() * width >= PARALLEL_WORK;
    most_similar_with(path, features, width, queries, refs, parallel)
}

fn most_similar_with(path: Path, features: &[f32], width: usize, queries: &[usize], refs: &[usize], parallel: bool) -> Vec<(usize, f32)> {
    assert!(!refs.is_empty(), "most_similar needs at least one reference row");
    let (nq, nr) = (queries.len(), refs.len());
    let mut out = vec![(0usize, f32::NAN); nq];
    if nq == 0 || width == 0 {
        // Zero-width features: every dot product is 0, so the first reference wins.
        out.fill((0, 0.0));
        return out;
    }
    // Zero padding of rows and width adds exact zeros, so it does not change the sums.
    // Rows are used in place when the width is already a multiple of the lanes.
    let pw = width.div_ceil(LANES).max(1) * LANES;
    let padded;
    let src: &[f32] = if pw == width {
        features
    } else {
        padded = pad_rows(features, width, pw);
        &padded
    };
    let zeros = vec![0.0f32; pw];
    let rows_of = |idx: &[usize], tile: usize| -> Vec<&[f32]> {
        let pad = idx.len().div_ceil(tile) * tile - idx.len();
        idx.iter().map(|&i| &src[i * pw..(i + 1) * pw]).chain(std::iter::repeat_n(&zeros[..], pad)).collect()
    };
    let tq = query_tile(simd::resolved::<Scan>(path));
    let (q, r) = (rows_of(queries, tq), rows_of(refs, TILE_R));
    // Blocks of reference rows that stay in L1 while every query tile of a chunk passes
    // over them: streaming all references from L2 per query tile starved the FMAs.
    let block_tiles = (BLOCK_BYTES / (TILE_R * pw * 4)).max(1);
    let chunk_rows = tq * CHUNK_TILES;
    let work = |(chunk, best): (usize, &mut [(usize, f32)])| {
        let q = &q[chunk * chunk_rows..(chunk * chunk_rows + best.len().div_ceil(tq) * tq)];
        simd::dispatch(path, Scan { q, r: &r, nr, pw, block_tiles, best });
    };
    if parallel {
        threads::install(|| out.par_chunks_mut(chunk_rows).enumerate().for_each(work));
    } else {
        out.chunks_mut(chunk_rows).enumerate().for_each(work);
    }
    out
}

/// `best[q] = (t, dot)`, the first `t < nr` maximising the dot product of query row
/// `q[q]` with reference row `r[t]`, for the query tiles of one chunk (`q` and `r` are
/// padded to whole tiles with zero rows, of [`query_tile`] and [`TILE_R`] rows), in blocks
/// of `block_tiles` reference tiles.
struct Scan<'a> {
    q: &'a [&'a [f32]],
    r: &'a [&'a [f32]],
    nr: usize,
    pw: usize,
    block_tiles: usize,
    best: &'a mut [(usize, f32)],
}

impl Kernel for Scan<'_> {
    type Output = ();
    const SITE: Site = Site::MatchingSimilarity;

    #[inline(always)]
    fn run<S: Isa>(self, isa: S) {
        let Scan { q, r, nr, pw, block_tiles, best } = self;
        match query_tile(S::PATH) {
            TILE_Q_AVX2 => scan_chunk::<S, TILE_Q_AVX2>(isa, q, r, nr, pw, block_tiles, best),
            _ => scan_chunk::<S, TILE_Q>(isa, q, r, nr, pw, block_tiles, best),
        }
    }
}

/// The tile kernel of a path: explicit FMA registers on the x86 paths (compiled for their
/// features however the scan around them is inlined), the portable loops elsewhere.
#[inline(always)]
fn tile<S: Isa, const Q: usize>(isa: S, q: &[&[f32]; Q], r: &[&[f32]; TILE_R], pw: usize, out: &mut [[f32; TILE_R]; Q]) {
    let _ = isa;
    match S::PATH {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: a value of `S` proves the CPU runs its path (see `simd::Isa`).
        // The AVX-512 tile has TILE_Q rows (see `query_tile`).
        Path::Avx512 => unsafe { tile_avx512(q[..].try_into().unwrap(), r, pw, (&mut out[..]).try_into().unwrap()) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Path::Avx2 => unsafe { tile_avx2(q, r, pw, out) },
        _ => tile_generic::<S, Q>(q, r, pw, out),
    }
}

/// The loop of [`Scan`], with the tile kernel of `S`.
#[inline(always)]
fn scan_chunk<S: Isa, const Q: usize>(
    isa: S,
    q: &[&[f32]],
    r: &[&[f32]],
    nr: usize,
    pw: usize,
    block_tiles: usize,
    best: &mut [(usize, f32)],
) {
    let ref_tiles = nr.div_ceil(TILE_R);
    // `(usize::MAX, -inf)` until a number is seen, so NaN never wins over one.
    best.fill((usize::MAX, f32::NEG_INFINITY));
    let mut dots = [[0.0f32; TILE_R]; Q];
    for b0 in (0..ref_tiles).step_by(block_tiles) {
        for (qs, best) in q.chunks_exact(Q).zip(best.chunks_mut(Q)) {
            let qs: &[&[f32]; Q] = qs.try_into().unwrap();
            for rb in b0..(b0 + block_tiles).min(ref_tiles) {
                tile(isa, qs, r[rb * TILE_R..(rb + 1) * TILE_R].try_into().unwrap(), pw, &mut dots);
                for (b, row) in best.iter_mut().zip(&dots) {
                    // A new maximum is rare after the first tiles: one test per row skips the scan.
                    let top = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    if top < b.1 || (top == b.1 && b.0 != usize::MAX) {
                        continue;
                    }
                    for (ri, &v) in row.iter().enumerate().take(nr - rb * TILE_R) {
                        // Visiting t in increasing order, `>` keeps the first maximum.
                        if v > b.1 || (v == b.1 && b.0 == usize::MAX) {
                            *b = (rb * TILE_R + ri, v);
                        }
                    }
                }
            }
        }
    }
    // All dots NaN: the first reference, as a row scan would give.
    for b in best.iter_mut().filter(|b| b.0 == usize::MAX) {
        *b = (0, f32::NAN);
    }
}

/// Reference dot product in the kernel's order on the FMA paths.
///
/// Lane `l` accumulates `a[d] * b[d]` for `d = l, l + 16, ...` with fused multiply-adds
/// from 0; the 16 lanes are summed as `s8[l] = x[l] + x[l + 8]`, `s4[l] = s8[l] + s8[l + 4]`,
/// `s2[l] = s4[l] + s4[l + 2]`, `s2[0] + s2[1]`.
pub fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    dot_lanes_as(a, b, f32::mul_add)
}

/// [`dot_lanes`] with the multiply-add of `S` (the reference of each path).
fn dot_lanes_as(a: &[f32], b: &[f32], mul_add: impl Fn(f32, f32, f32) -> f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    for (d, (x, y)) in a.iter().zip(b).enumerate() {
        acc[d % LANES] = mul_add(*x, *y, acc[d % LANES]);
    }
    reduce_lanes(&acc)
}

#[inline(always)]
fn reduce_lanes(x: &[f32; LANES]) -> f32 {
    let mut s8 = [0.0f32; 8];
    for l in 0..8 {
        s8[l] = x[l] + x[l + 8];
    }
    let s4 = [s8[0] + s8[4], s8[1] + s8[5], s8[2] + s8[6], s8[3] + s8[7]];
    let s2 = [s4[0] + s4[2], s4[1] + s4[3]];
    s2[0] + s2[1]
}

/// `features` `(n, width)` copied into `(n, padded_width)` rows with zeros on the right.
fn pad_rows(features: &[f32], width: usize, padded_width: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; features.len() / width.max(1) * padded_width];
    for (dst, src) in out.chunks_exact_mut(padded_width).zip(features.chunks_exact(width.max(1))) {
        dst[..width].copy_from_slice(&src[..width]);
    }
    out
}

/// [`tile_generic`] with explicit AVX-512 registers: one `zmm` per lane vector, the four
/// reference vectors loaded once per step (LLVM otherwise re-loads them per query row).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512(q: &[&[f32]; TILE_Q], r: &[&[f32]; TILE_R], pw: usize, out: &mut [[f32; TILE_R]; TILE_Q]) {
    use std::arch::x86_64::*;
    assert!(q.iter().chain(r).all(|row| row.len() == pw) && pw.is_multiple_of(LANES));
    let (qp, rp): ([*const f32; TILE_Q], [*const f32; TILE_R]) = (q.map(<[f32]>::as_ptr), r.map(<[f32]>::as_ptr));
    // Flat accumulators with constant indices after unrolling, so they all stay in registers.
    let mut acc = [_mm512_setzero_ps(); TILE_Q * TILE_R];
    for d in (0..pw).step_by(LANES) {
        // SAFETY: `d + 15 < pw`, the length of every row asserted above.
        let rv: [__m512; TILE_R] = std::array::from_fn(|ri| unsafe { _mm512_loadu_ps(rp[ri].add(d)) });
        let qv: [__m512; TILE_Q] = std::array::from_fn(|qi| unsafe { _mm512_loadu_ps(qp[qi].add(d)) });
        for qi in 0..TILE_Q {
            for ri in 0..TILE_R {
                acc[qi * TILE_R + ri] = _mm512_fmadd_ps(qv[qi], rv[ri], acc[qi * TILE_R + ri]);
            }
        }
    }
    for (o, acc_q) in out.iter_mut().zip(acc.chunks_exact(TILE_R)) {
        *o = reduce4_avx512(acc_q.try_into().unwrap());
    }
}

/// [`reduce_lanes`] of four vectors at once: each step adds the same lane pairs, for all
/// four in one register (128-bit block `i` of a step's result belongs to vector `i`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn reduce4_avx512(x: &[std::arch::x86_64::__m512; 4]) -> [f32; 4] {
    use std::arch::x86_64::*;
    // s8 = lanes l + (l + 8): blocks 0-1 of a vector plus its blocks 2-3; [s8(a), s8(b)] per register.
    let ab = _mm512_add_ps(_mm512_shuffle_f32x4(x[0], x[1], 0x44), _mm512_shuffle_f32x4(x[0], x[1], 0xEE));
    let cd = _mm512_add_ps(_mm512_shuffle_f32x4(x[2], x[3], 0x44), _mm512_shuffle_f32x4(x[2], x[3], 0xEE));
    // s4 = s8 lanes l + (l + 4): block 0 plus block 1 of each s8; block i is vector i.
    let s4 = _mm512_add_ps(_mm512_shuffle_f32x4(ab, cd, 0x88), _mm512_shuffle_f32x4(ab, cd, 0xDD));
    // s2 = lanes l + (l + 2), then lane 0 + lane 1, within each block.
    let s2 = _mm512_add_ps(s4, _mm512_permute_ps(s4, 0xEE));
    let s1 = _mm512_add_ps(s2, _mm512_permute_ps(s2, 0x55));
    let mut lanes = [0.0f32; 16];
    // SAFETY: `lanes` holds 16 floats.
    unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), s1) };
    [lanes[0], lanes[4], lanes[8], lanes[12]]
}

/// Lanes of [`LANES`] a pass of the portable tile covers: one 128-bit register, the
/// baseline of x86_64 (SSE2) and aarch64 (NEON).
const GROUP: usize = 4;
/// Reference rows per pass of the tile kernels: with all [`TILE_Q`] query rows, the
/// accumulators of a pass fill half of the 16 vector registers.
const PASS_R: usize = 2;

/// Dot products of `Q` packed query rows with `TILE_R` packed reference rows
/// (`pw` a multiple of [`LANES`]), in passes over [`GROUP`] lanes and [`PASS_R`]
/// reference rows, so the `Q * PASS_R` lane accumulators of a pass stay in
/// registers (all 16 lanes of the whole tile at once spill on SSE2 and NEON).
#[inline(always)]
fn tile_generic<S: Isa, const Q: usize>(q: &[&[f32]; Q], r: &[&[f32]; TILE_R], pw: usize, out: &mut [[f32; TILE_R]; Q]) {
    let steps = pw / LANES;
    // Rows as `steps` lane vectors each, so the loop below indexes without bounds checks.
    let qs: [&[[f32; LANES]]; Q] = q.map(|row| &row.as_chunks::<LANES>().0[..steps]);
    let rs: [&[[f32; LANES]]; TILE_R] = r.map(|row| &row.as_chunks::<LANES>().0[..steps]);
    let mut lanes = [[[0.0f32; LANES]; TILE_R]; Q];
    for r0 in (0..TILE_R).step_by(PASS_R) {
        for g in (0..LANES).step_by(GROUP) {
            let mut acc = [[[0.0f32; GROUP]; PASS_R]; Q];
            for d in 0..steps {
                for ri in 0..PASS_R {
                    let b = &rs[r0 + ri][d];
                    for qi in 0..Q {
                        let a = &qs[qi][d];
                        for l in 0..GROUP {
                            acc[qi][ri][l] = S::mul_add(a[g + l], b[g + l], acc[qi][ri][l]);
                        }
                    }
                }
            }
            for qi in 0..Q {
                for ri in 0..PASS_R {
                    lanes[qi][r0 + ri][g..g + GROUP].copy_from_slice(&acc[qi][ri]);
                }
            }
        }
    }
    for qi in 0..Q {
        for ri in 0..TILE_R {
            out[qi][ri] = reduce_lanes(&lanes[qi][ri]);
        }
    }
}

/// [`tile_generic`] in AVX2 registers: lanes 0-7 and 8-15 of a row as two passes of
/// `ymm` accumulators, [`PASS_R`] reference rows at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const Q: usize>(q: &[&[f32]; Q], r: &[&[f32]; TILE_R], pw: usize, out: &mut [[f32; TILE_R]; Q]) {
    use std::arch::x86_64::*;
    assert!(q.iter().chain(r).all(|row| row.len() == pw) && pw.is_multiple_of(LANES));
    let (qp, rp): ([*const f32; Q], [*const f32; TILE_R]) = (q.map(<[f32]>::as_ptr), r.map(<[f32]>::as_ptr));
    // s8[qi][ri]: lanes l + (l + 8) of query qi with reference ri.
    let mut s8 = [[_mm256_setzero_ps(); TILE_R]; Q];
    for r0 in (0..TILE_R).step_by(PASS_R) {
        // halves[h][qi][ri]: lanes 8h..8h + 8 of query qi with reference r0 + ri.
        let mut halves = [[[_mm256_setzero_ps(); PASS_R]; Q]; 2];
        for (h, acc) in halves.iter_mut().enumerate() {
            for d in (8 * h..pw).step_by(LANES) {
                // SAFETY: `d + 7 < pw`, the length of every row asserted above.
                let rv: [__m256; PASS_R] = std::array::from_fn(|ri| unsafe { _mm256_loadu_ps(rp[r0 + ri].add(d)) });
                for qi in 0..Q {
                    // SAFETY: as above.
                    let qv = unsafe { _mm256_loadu_ps(qp[qi].add(d)) };
                    for ri in 0..PASS_R {
                        acc[qi][ri] = _mm256_fmadd_ps(qv, rv[ri], acc[qi][ri]);
                    }
                }
            }
        }
        for qi in 0..Q {
            for ri in 0..PASS_R {
                s8[qi][r0 + ri] = _mm256_add_ps(halves[0][qi][ri], halves[1][qi][ri]);
            }
        }
    }
    // Two query rows' four dot products at once.
    const { assert!(Q.is_multiple_of(2) && TILE_R == 4) };
    for (pair, rows) in out.chunks_exact_mut(2).enumerate() {
        let [a, b] = [s8[2 * pair], s8[2 * pair + 1]];
        let v = reduce8_avx2(&[a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]]);
        rows[0] = [v[0], v[4], v[1], v[5]];
        rows[1] = [v[2], v[6], v[3], v[7]];
    }
}

/// [`reduce_lanes`] of eight dot products from their lane sums `s8 = lanes l + (l + 8)`,
/// each step for several products in one register: on Zen 2 the similarity scan took 7 %
/// less time than with a horizontal reduction per product (a fifth of the scan's time
/// went to those). Returns the sums of `[v0, v2, v4, v6, v1, v3, v5, v7]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn reduce8_avx2(v: &[std::arch::x86_64::__m256; 8]) -> [f32; 8] {
    use std::arch::x86_64::*;
    // s4 = lanes l + (l + 4): [s4(v_2k) | s4(v_2k+1)].
    let s4: [__m256; 4] = std::array::from_fn(|k| {
        let (x, y) = (v[2 * k], v[2 * k + 1]);
        _mm256_add_ps(_mm256_permute2f128_ps(x, y, 0x20), _mm256_permute2f128_ps(x, y, 0x31))
    });
    // s2 = lanes l + (l + 2): [v0 v0 v2 v2 | v1 v1 v3 v3] and the same for v4-v7.
    let s2 = |x: __m256, y: __m256| _mm256_add_ps(_mm256_shuffle_ps(x, y, 0x44), _mm256_shuffle_ps(x, y, 0xEE));
    let (lo, hi) = (s2(s4[0], s4[1]), s2(s4[2], s4[3]));
    // Lane 0 + lane 1: [v0 v2 v4 v6 | v1 v3 v5 v7].
    let s1 = _mm256_add_ps(_mm256_shuffle_ps(lo, hi, 0x88), _mm256_shuffle_ps(lo, hi, 0xDD));
    let mut sums = [0.0f32; 8];
    // SAFETY: `sums` holds 8 floats.
    unsafe { _mm256_storeu_ps(sums.as_mut_ptr(), s1) };
    sums
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The dot product `path` computes, in the reference order.
    fn reference_dot(path: Path, a: &[f32], b: &[f32]) -> f32 {
        if path.fuses_multiply_add() {
            dot_lanes(a, b)
        } else {
            dot_lanes_as(a, b, |x, y, c| x * y + c)
        }
    }

    /// Checks `got` against a row scan of [`reference_dot`]: the first maximum, bit for bit.
    fn check_against_rows(path: Path, features: &[f32], width: usize, queries: &[usize], refs: &[usize], got: &[(usize, f32)]) {
        let row = |i: usize| &features[i * width..(i + 1) * width];
        for (&q, &(t, v)) in queries.iter().zip(got) {
            let dots: Vec<f32> = refs.iter().map(|&r| reference_dot(path, row(q), row(r))).collect();
            let first = dots.iter().position(|&d| d == dots.iter().cloned().fold(f32::MIN, f32::max)).unwrap();
            assert_eq!((t, v.to_bits()), (first, dots[first].to_bits()), "query {q} on {path}");
        }
    }

    #[test]
    fn most_similar_across_blocks_and_chunks() {
        // 300 queries span several chunks and 70 references several L1 blocks at width 256;
        // duplicated reference rows make ties that must go to the first.
        let (width, n) = (256, 400);
        let mut features: Vec<f32> = (0..n * width).map(|i| ((i * 7919 % 1009) as f32 - 504.0) / 97.0).collect();
        features.copy_within(310 * width..311 * width, 340 * width);
        let queries: Vec<usize> = (0..300).collect();
        let refs: Vec<usize> = (300..370).collect();
        for path in simd::available() {
            let got = most_similar_with(path, &features, width, &queries, &refs, false);
            assert_eq!(got, most_similar_with(path, &features, width, &queries, &refs, true), "{path}");
            check_against_rows(path, &features, width, &queries, &refs, &got);
            assert!(got.iter().all(|&(t, _)| t != 40), "ref 340 duplicates ref 310 (t = 10), which comes first");
        }
    }

    #[test]
    fn most_similar_matches_reference_order() {
        let width = 37;
        let n = 11;
        let mut features: Vec<f32> = (0..n * width).map(|i| ((i * 7919 % 113) as f32 - 56.0) / 17.0).collect();
        // Rows 6 and 8 equal: a tie, the earlier reference must win.
        let row6 = features[6 * width..7 * width].to_vec();
        features[8 * width..9 * width].copy_from_slice(&row6);
        let queries = [3, 0, 10, 4, 4, 6];
        let refs = [1, 2, 5, 8, 6, 7, 9];
        let wide: Vec<f32> = (0..n * 32).map(|i| ((i * 31 % 17) as f32 - 8.0) / 3.0).collect();
        for path in simd::available() {
            let got = most_similar_with(path, &features, width, &queries, &refs, false);
            assert_eq!(got, most_similar_with(path, &features, width, &queries, &refs, true), "threads change nothing");
            check_against_rows(path, &features, width, &queries, &refs, &got);
            assert_eq!(got[5].0, 3, "query 6 ties refs 8 (t = 3) and 6 (t = 4)");
            // A width that needs no padding takes the rows in place: the same values.
            let got = most_similar_with(path, &wide, 32, &queries, &refs, false);
            check_against_rows(path, &wide, 32, &queries, &refs, &got);
        }
    }

    #[test]
    fn every_tile_height_and_remainder() {
        // 1-25 queries and 1-9 references: every remainder of the 4- and 6-row query tiles
        // and of the 4-row reference tiles, one chunk and several (CHUNK_TILES tiles).
        let (width, n) = (48, 40);
        let features: Vec<f32> = (0..n * width).map(|i| ((i * 7919 % 211) as f32 - 105.0) / 13.0).collect();
        for path in simd::available() {
            assert_eq!(query_tile(path), if path == Path::Avx2 { TILE_Q_AVX2 } else { TILE_Q });
            for nq in 1..=25 {
                for nr in 1..=9 {
                    let queries: Vec<usize> = (0..nq).collect();
                    let refs: Vec<usize> = (30..30 + nr).collect();
                    let got = most_similar_with(path, &features, width, &queries, &refs, false);
                    check_against_rows(path, &features, width, &queries, &refs, &got);
                }
            }
            let queries: Vec<usize> = (0..n).cycle().take(TILE_Q_AVX2 * CHUNK_TILES + 5).collect();
            let refs: Vec<usize> = (0..7).collect();
            let got = most_similar_with(path, &features, width, &queries, &refs, false);
            assert_eq!(got, most_similar_with(path, &features, width, &queries, &refs, true), "{path}");
            check_against_rows(path, &features, width, &queries, &refs, &got);
        }
    }

    #[test]
    fn every_path_agrees_with_the_generic_one() {
        // Small integers: every product and sum is exact, so fused or not, all paths give
        // the same bits; a width of 300 pads, ties come from repeated rows.
        let (width, n) = (300, 90);
        let mut exact: Vec<f32> = (0..n * width).map(|i| ((i * 7919 % 13) as f32) - 6.0).collect();
        exact.copy_within(..width, 50 * width);
        let queries: Vec<usize> = (0..40).collect();
        let refs: Vec<usize> = (40..90).collect();
        let generic = most_similar_with(Path::Generic, &exact, width, &queries, &refs, false);
        // Real-valued features: the same argmax wherever it wins by more than rounding.
        let real: Vec<f32> = (0..n * width).map(|i| ((i * 7919 % 1009) as f32 - 504.0) / 97.0).collect();
        let generic_real = most_similar_with(Path::Generic, &real, width, &queries, &refs, false);
        for path in simd::available() {
            assert_eq!(most_similar_with(path, &exact, width, &queries, &refs, false), generic, "{path}");
            for (&(t, v), &(tg, vg)) in most_similar_with(path, &real, width, &queries, &refs, false).iter().zip(&generic_real) {
                assert!((v - vg).abs() <= 1e-3 * vg.abs().max(1.0), "{path}: {v} vs {vg}");
                assert!(t == tg || (v - vg).abs() <= 1e-3 * vg.abs().max(1.0), "{path}");
            }
        }
    }
}
