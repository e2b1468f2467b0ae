//! DIPM: the Difficulty-aware Instance Pair Matcher (paper Sec. III-B, Fig. 3).
//!
//! Given `N_L` LiDAR and `N_C` camera instances (boxes, features, labels):
//!
//! * Stage 1 (LiDAR-dominant, easy instance pairs). For every LiDAR instance `i`,
//!   `j_i = argmax_j IoU_BEV(L_i, C_j)` (the first `j` on ties), kept only if
//!   `IoU(L_i, C_{j_i}) >= eta`. When several LiDAR instances keep the same `j`, the
//!   one with the highest IoU wins it (ties: the lowest LiDAR index) and the others
//!   stay unmatched (no second choice). Then the category-group filter drops every
//!   pair whose labels are in different groups (both instances count as unmatched).
//!   Output `eip`: rows `[lidar, camera]` sorted by LiDAR index, with their IoUs.
//! * Stage 2 (same-modality similarity, hard instance pairs). With the EIP rows
//!   `e = 0..N_E`: for each camera instance `k` not in the EIP,
//!   `t = argmax_e <f^C_k, f^C_{eip[e].camera}>` (first on ties) gives the C-HIP row
//!   `[k, eip[t].lidar]`; for each LiDAR instance `i` not in the EIP,
//!   `t = argmax_e <f^L_i, f^L_{eip[e].lidar}>` gives the L-HIP row
//!   `[i, eip[t].camera]`. A row whose two labels are in different groups is dropped.
//!   No EIP gives no HIP.
//!
//! Dot products are computed in `f32` in one fixed order (see [`dot_lanes`]), so the
//! result is the same for any number of threads and any SIMD level.

use std::ops::Range;

use rayon::prelude::*;

use crate::boxes::Box3d;
use crate::error::{Error, Result};
use crate::grouping::GroupTable;
use crate::iou;
use crate::threads;

/// One modality's instances: `boxes[n]`, `features` row-major `(n, width)`, `labels[n]`.
#[derive(Debug, Clone, Copy)]
pub struct Instances<'a> {
    pub boxes: &'a [Box3d],
    pub features: &'a [f32],
    pub width: usize,
    pub labels: &'a [i64],
}

/// Argument names used in the errors about one modality.
#[derive(Debug, Clone, Copy)]
pub struct ArgumentNames {
    pub boxes: &'static str,
    pub features: &'static str,
    pub labels: &'static str,
}

/// The names of `match_instances`' LiDAR arguments.
pub const LIDAR_ARGUMENTS: ArgumentNames = ArgumentNames { boxes: "lidar_boxes", features: "lidar_features", labels: "lidar_labels" };
/// The names of `match_instances`' camera arguments.
pub const CAMERA_ARGUMENTS: ArgumentNames = ArgumentNames { boxes: "camera_boxes", features: "camera_features", labels: "camera_labels" };

impl Instances<'_> {
    /// Number of instances.
    pub fn len(&self) -> usize {
        self.boxes.len()
    }

    /// True when there are no instances.
    pub fn is_empty(&self) -> bool {
        self.boxes.is_empty()
    }

    /// Checks that the three arrays describe the same instances and hold finite values.
    pub fn validate(&self, names: ArgumentNames) -> Result<()> {
        let n = self.len();
        if self.features.len() != n * self.width {
            return Err(Error::invalid(
                names.features,
                format!(
                    "expected {n} rows of width {} ({} values, one per box of {}), got {} values",
                    self.width,
                    n * self.width,
                    names.boxes,
                    self.features.len()
                ),
            ));
        }
        if self.labels.len() != n {
            return Err(Error::invalid(
                names.labels,
                format!("expected {n} labels (one per box of {}), got {}", names.boxes, self.labels.len()),
            ));
        }
        let finite = |b: &Box3d| [b.x, b.y, b.dx, b.dy, b.yaw].iter().all(|v| v.is_finite());
        if let Some(i) = self.boxes.iter().position(|b| !finite(b)) {
            return Err(Error::invalid(names.boxes, format!("box {i} has a non-finite BEV value")));
        }
        if !all_finite(self.features) {
            let p = self.features.iter().position(|v| !v.is_finite()).unwrap_or(0);
            return Err(Error::invalid(names.features, format!("row {} has a non-finite value", p / self.width.max(1))));
        }
        Ok(())
    }
}

/// True when no value is NaN or infinite.
fn all_finite(values: &[f32]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the feature was detected at run time.
        return unsafe { all_finite_avx2(values) };
    }
    all_finite_generic(values)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn all_finite_avx2(values: &[f32]) -> bool {
    all_finite_generic(values)
}

/// Non-finite floats are those with all exponent bits set: the largest masked exponent
/// tells, and an integer max reduction vectorises.
#[inline(always)]
fn all_finite_generic(values: &[f32]) -> bool {
    const EXPONENT: u32 = 0x7f80_0000;
    values.iter().fold(0u32, |m, v| m.max(v.to_bits() & EXPONENT)) != EXPONENT
}

/// DIPM output. Index pairs are `[usize; 2]` rows in the order documented per field.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Matches {
    /// Easy instance pairs `[lidar, camera]`, sorted by LiDAR index.
    pub eip: Vec<[usize; 2]>,
    /// BEV IoU of each EIP row.
    pub eip_iou: Vec<f32>,
    /// Camera-centric hard pairs `[camera, lidar]`, sorted by camera index.
    pub c_hip: Vec<[usize; 2]>,
    /// Camera-feature dot product of each C-HIP row with its EIP camera instance.
    pub c_hip_similarity: Vec<f32>,
    /// LiDAR-centric hard pairs `[lidar, camera]`, sorted by LiDAR index.
    pub l_hip: Vec<[usize; 2]>,
    /// LiDAR-feature dot product of each L-HIP row with its EIP LiDAR instance.
    pub l_hip_similarity: Vec<f32>,
}

/// Runs both DIPM stages (see the module docs).
///
/// `iou_threshold` is the paper's `eta`; `groups` maps labels to category groups.
pub fn match_instances(lidar: &Instances, camera: &Instances, iou_threshold: f32, groups: &GroupTable) -> Result<Matches> {
    lidar.validate(LIDAR_ARGUMENTS)?;
    camera.validate(CAMERA_ARGUMENTS)?;
    if iou_threshold.is_nan() {
        return Err(Error::invalid("iou_threshold", "is NaN"));
    }
    let lidar_groups = groups.groups_of(LIDAR_ARGUMENTS.labels, lidar.labels)?;
    let camera_groups = groups.groups_of(CAMERA_ARGUMENTS.labels, camera.labels)?;

    let candidates = lidar_dominant_pairs(&best_camera_above(lidar.boxes, camera.boxes, iou_threshold), camera.len(), iou_threshold);
    let easy: Vec<(usize, usize, f32)> = candidates.into_iter().filter(|&(i, j, _)| lidar_groups[i] == camera_groups[j]).collect();

    let mut out = Matches {
        eip: easy.iter().map(|&(i, j, _)| [i, j]).collect(),
        eip_iou: easy.iter().map(|&(_, _, v)| v).collect(),
        ..Matches::default()
    };
    if easy.is_empty() {
        return Ok(out);
    }
    let eip_lidar: Vec<usize> = easy.iter().map(|p| p.0).collect();
    let eip_camera: Vec<usize> = easy.iter().map(|p| p.1).collect();

    // C-HIP: unmatched camera instances against the EIP camera instances.
    let camera_unmatched = unmatched(camera.len(), &eip_camera);
    for (k, (t, sim)) in camera_unmatched.iter().zip(most_similar(camera.features, camera.width, &camera_unmatched, &eip_camera)) {
        let l = eip_lidar[t];
        if camera_groups[*k] == lidar_groups[l] {
            out.c_hip.push([*k, l]);
            out.c_hip_similarity.push(sim);
        }
    }
    // L-HIP: unmatched LiDAR instances against the EIP LiDAR instances.
    let lidar_unmatched = unmatched(lidar.len(), &eip_lidar);
    for (i, (t, sim)) in lidar_unmatched.iter().zip(most_similar(lidar.features, lidar.width, &lidar_unmatched, &eip_lidar)) {
        let c = eip_camera[t];
        if lidar_groups[*i] == camera_groups[c] {
            out.l_hip.push([*i, c]);
            out.l_hip_similarity.push(sim);
        }
    }
    Ok(out)
}

/// Stage 1's candidate of every LiDAR box: `(j, IoU)` with `j` the first argmax of its
/// row of the rotated BEV IoU matrix [`iou::iou_bev_matrix`] (`(0, 0.0)` when the row
/// is all zeros); empty when there are no camera boxes.
///
/// The same answer without the matrix: `iou::iou_rect` runs only on the pairs whose
/// axis-aligned footprints overlap (a sweep over the camera boxes sorted by `x_min`);
/// every other pair has disjoint footprints and IoU exactly 0. With proposals spread
/// over a scene this skips almost all of the `N_L * N_C` pairs.
pub fn best_camera(lidar: &[Box3d], camera: &[Box3d]) -> Vec<(usize, f32)> {
    best_camera_above(lidar, camera, f32::NEG_INFINITY)
}

/// [`best_camera`] where only rows whose best IoU reaches `threshold` must be exact
/// (the others are dropped by stage 1 anyway): pairs whose IoU bound is below
/// `threshold` are skipped. The bound takes the intersection as at most the overlap
/// of the (widened) axis-aligned footprints and the smaller area; a margin far above
/// rounding keeps every pair whose computed IoU could reach `threshold`.
fn best_camera_above(lidar: &[Box3d], camera: &[Box3d], threshold: f32) -> Vec<(usize, f32)> {
    if camera.is_empty() {
        return Vec::new();
    }
    let (rl, rc) = (iou::prepare(lidar), iou::prepare(camera));
    let al: Vec<[f64; 4]> = rl.iter().map(widened_bounds).collect();
    let cols = Columns::new(&rc);
    let floor = threshold as f64 - 1e-6;
    let row = |i: usize| {
        let (a, area_l) = (&al[i], rl[i].area());
        let lo = cols.x0.partition_point(|&x| x < a[0] - cols.widest);
        let hi = cols.x0.partition_point(|&x| x <= a[2]);
        let mut best = (0usize, 0.0f32);
        let mut keep = [0u8; SWEEP_CHUNK];
        for start in (lo..hi).step_by(SWEEP_CHUNK) {
            let end = (start + SWEEP_CHUNK).min(hi);
            cols.filter(a, area_l, floor, start..end, &mut keep);
            for (w, word) in keep[..end - start].chunks(8).enumerate() {
                if word.iter().all(|&k| k == 0) {
                    continue;
                }
                for (t, _) in word.iter().enumerate().filter(|(_, &k)| k != 0) {
                    let j = cols.order[start + w * 8 + t];
                    // The tighter bound in the LiDAR box's frame, with the same margins.
                    let inter = (rl[i].overlap_bound(&rc[j]) * (1.0 + 1e-9) + 1e-12).min(area_l.min(rc[j].area()));
                    if inter < floor * (area_l + rc[j].area() - inter) {
                        continue;
                    }
                    let v = iou::iou_rect(&rl[i], &rc[j]);
                    // Candidates come in x order: ties go to the lower index explicitly.
                    if v > best.1 || (v == best.1 && j < best.0) {
                        best = (j, v);
                    }
                }
            }
        }
        best
    };
    if lidar.len() * camera.len() >= PARALLEL_PAIRS {
        threads::install(|| (0..lidar.len()).into_par_iter().map(row).collect())
    } else {
        (0..lidar.len()).map(row).collect()
    }
}

/// Above this many box pairs the IoU rows are split across threads.
const PARALLEL_PAIRS: usize = 1 << 18;

/// Camera pairs tested per step of the sweep in [`best_camera_above`].
const SWEEP_CHUNK: usize = 64;

/// Camera footprints sorted by `x_min`, as columns for the sweep's pair filter.
struct Columns {
    order: Vec<usize>,
    x0: Vec<f64>,
    y0: Vec<f64>,
    x1: Vec<f64>,
    y1: Vec<f64>,
    area: Vec<f64>,
    /// Largest `x_max - x_min`: a box overlapping `[a, b]` along x has `x_min >= a - widest`.
    widest: f64,
}

impl Columns {
    fn new(rects: &[iou::BevRect]) -> Self {
        let bounds: Vec<[f64; 4]> = rects.iter().map(widened_bounds).collect();
        let mut order: Vec<usize> = (0..rects.len()).collect();
        order.sort_unstable_by(|&a, &b| bounds[a][0].total_cmp(&bounds[b][0]));
        let col = |c: usize| order.iter().map(|&j| bounds[j][c]).collect::<Vec<f64>>();
        let (x0, y0, x1, y1) = (col(0), col(1), col(2), col(3));
        let area = order.iter().map(|&j| rects[j].area()).collect();
        let widest = bounds.iter().map(|b| b[2] - b[0]).fold(0.0f64, f64::max);
        Columns { order, x0, y0, x1, y1, area, widest }
    }
}

impl Columns {
    /// `keep[t] = 1` where camera `start + t` of `window` may reach IoU `floor` with the
    /// LiDAR footprint of bounds `a` and area `area_l`: the bounds overlap, and the
    /// intersection bound (bounds overlap, at most the smaller area) passes.
    fn filter(&self, a: &[f64; 4], area_l: f64, floor: f64, window: Range<usize>, keep: &mut [u8; SWEEP_CHUNK]) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the feature was detected at run time.
            return unsafe { self.filter_avx2(a, area_l, floor, window, keep) };
        }
        self.filter_generic(a, area_l, floor, window, keep)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn filter_avx2(&self, a: &[f64; 4], area_l: f64, floor: f64, window: Range<usize>, keep: &mut [u8; SWEEP_CHUNK]) {
        self.filter_generic(a, area_l, floor, window, keep)
    }

    /// Branch-free, so it vectorises (inputs are finite: `min` / `max` need no NaN care).
    #[inline(always)]
    fn filter_generic(&self, a: &[f64; 4], area_l: f64, floor: f64, window: Range<usize>, keep: &mut [u8; SWEEP_CHUNK]) {
        let min = |x: f64, y: f64| if x < y { x } else { y };
        let max = |x: f64, y: f64| if x > y { x } else { y };
        let w = window;
        let columns =
            self.x0[w.clone()].iter().zip(&self.y0[w.clone()]).zip(&self.x1[w.clone()]).zip(&self.y1[w.clone()]).zip(&self.area[w]);
        for (k, ((((&x0, &y0), &x1), &y1), &area_c)) in keep.iter_mut().zip(columns) {
            let overlaps = (x1 >= a[0]) & (y0 <= a[3]) & (a[1] <= y1);
            let overlap = (min(a[2], x1) - max(a[0], x0)) * (min(a[3], y1) - max(a[1], y0));
            let inter = min(overlap, min(area_l, area_c));
            // NaN bound (`-inf * 0` with no threshold and zero areas): keep, as the scalar test did.
            let bound = floor * (area_l + area_c - inter);
            *k = (overlaps & ((inter >= bound) | bound.is_nan())) as u8;
        }
    }
}

/// A footprint's axis-aligned bounds `(x_min, y_min, x_max, y_max)`, widened by a margin
/// far above rounding so they contain every point the clipping computes.
fn widened_bounds(r: &iou::BevRect) -> [f64; 4] {
    let b = r.bounds();
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let margin = 1e-6 * (1.0 + scale + (b[2] - b[0]) + (b[3] - b[1]));
    [b[0] - margin, b[1] - margin, b[2] + margin, b[3] + margin]
}

/// Stage 1 before the group filter, from each LiDAR row's first argmax `(j, IoU)`.
///
/// Returns `(lidar, camera, iou)` sorted by LiDAR index: the candidates with
/// `iou >= threshold`, and for a camera index kept by several rows only the row of
/// highest IoU (ties: lowest row). NaN IoUs are never kept.
pub fn lidar_dominant_pairs(best: &[(usize, f32)], n_camera: usize, threshold: f32) -> Vec<(usize, usize, f32)> {
    // owner[j] = (lidar, iou) of the current winner of camera j.
    let mut owner: Vec<Option<(usize, f32)>> = vec![None; n_camera];
    for (i, &(j, v)) in best.iter().enumerate() {
        if v >= threshold && owner[j].is_none_or(|(_, w)| v > w) {
            owner[j] = Some((i, v));
        }
    }
    let mut pairs: Vec<(usize, usize, f32)> = owner.iter().enumerate().filter_map(|(j, o)| o.map(|(i, v)| (i, j, v))).collect();
    pairs.sort_unstable_by_key(|p| p.0);
    pairs
}

/// The indices in `0..n` that are not in `matched`, ascending.
fn unmatched(n: usize, matched: &[usize]) -> Vec<usize> {
    let mut is_matched = vec![false; n];
    for &m in matched {
        is_matched[m] = true;
    }
    (0..n).filter(|&i| !is_matched[i]).collect()
}

/// Logical SIMD width of the dot products: element `d` of a row goes to lane `d % LANES`.
pub const LANES: usize = 16;
/// Query rows per register tile.
const TILE_Q: usize = 4;
/// Reference rows per register tile.
const TILE_R: usize = 4;
/// Bytes of reference rows per L1 block of [`most_similar`].
const BLOCK_BYTES: usize = 24 << 10;
/// Query tiles per job of [`most_similar`].
const CHUNK_TILES: usize = 32;
/// Above this many multiply-adds the queries are split across threads.
const PARALLEL_WORK: usize = 1 << 22;

/// `(t, dot)` per query: the first `t` maximising `<features[queries[q]], features[refs[t]]>`.
///
/// `refs` must not be empty. Dot products follow [`dot_lanes`]; NaN (from `inf - inf`)
/// never wins over a number.
pub fn most_similar(features: &[f32], width: usize, queries: &[usize], refs: &[usize]) -> Vec<(usize, f32)> {
    let parallel = queries.len() * refs.len() * width >= PARALLEL_WORK;
    most_similar_with(features, width, queries, refs, parallel)
}

fn most_similar_with(features: &[f32], width: usize, queries: &[usize], refs: &[usize], parallel: bool) -> Vec<(usize, f32)> {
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
    let (q, r) = (rows_of(queries, TILE_Q), rows_of(refs, TILE_R));
    // Blocks of reference rows that stay in L1 while every query tile of a chunk passes
    // over them: streaming all references from L2 per query tile starved the FMAs.
    let block_tiles = (BLOCK_BYTES / (TILE_R * pw * 4)).max(1);
    let chunk_rows = TILE_Q * CHUNK_TILES;
    let work = |(chunk, best): (usize, &mut [(usize, f32)])| {
        let qs = &q[chunk * chunk_rows..(chunk * chunk_rows + best.len().div_ceil(TILE_Q) * TILE_Q)];
        scan_chunk(qs, &r, nr, pw, block_tiles, best);
    };
    if parallel {
        threads::install(|| out.par_chunks_mut(chunk_rows).enumerate().for_each(work));
    } else {
        out.chunks_mut(chunk_rows).enumerate().for_each(work);
    }
    out
}

/// [`scan_chunk_with`] with the fastest tile kernel this CPU runs (all give identical
/// results); the kernel is inlined into the scan, which is compiled for its features.
fn scan_chunk(q: &[&[f32]], r: &[&[f32]], nr: usize, pw: usize, block_tiles: usize, best: &mut [(usize, f32)]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the feature was detected at run time.
            return unsafe { scan_chunk_avx512(q, r, nr, pw, block_tiles, best) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the features were detected at run time.
            return unsafe { scan_chunk_avx2(q, r, nr, pw, block_tiles, best) };
        }
    }
    scan_chunk_with(q, r, nr, pw, block_tiles, best, tile_generic)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn scan_chunk_avx512(q: &[&[f32]], r: &[&[f32]], nr: usize, pw: usize, block_tiles: usize, best: &mut [(usize, f32)]) {
    // SAFETY (of the kernel call): this function runs only where avx512f was detected.
    scan_chunk_with(q, r, nr, pw, block_tiles, best, |qs, rs, pw, out| unsafe { tile_avx512(qs, rs, pw, out) })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn scan_chunk_avx2(q: &[&[f32]], r: &[&[f32]], nr: usize, pw: usize, block_tiles: usize, best: &mut [(usize, f32)]) {
    scan_chunk_with(q, r, nr, pw, block_tiles, best, tile_generic)
}

/// `best[q] = (t, dot)`, the first `t < nr` maximising the dot product of query row
/// `q[q]` with reference row `r[t]`, for the query tiles of one chunk (`q` and `r` are
/// padded to whole tiles with zero rows).
#[inline(always)]
fn scan_chunk_with(
    q: &[&[f32]],
    r: &[&[f32]],
    nr: usize,
    pw: usize,
    block_tiles: usize,
    best: &mut [(usize, f32)],
    kernel: impl Fn(&[&[f32]; TILE_Q], &[&[f32]; TILE_R], usize, &mut [[f32; TILE_R]; TILE_Q]),
) {
    let ref_tiles = nr.div_ceil(TILE_R);
    // `(usize::MAX, -inf)` until a number is seen, so NaN never wins over one.
    best.fill((usize::MAX, f32::NEG_INFINITY));
    let mut tile = [[0.0f32; TILE_R]; TILE_Q];
    for b0 in (0..ref_tiles).step_by(block_tiles) {
        for (qs, best) in q.chunks_exact(TILE_Q).zip(best.chunks_mut(TILE_Q)) {
            let qs: &[&[f32]; TILE_Q] = qs.try_into().unwrap();
            for rb in b0..(b0 + block_tiles).min(ref_tiles) {
                kernel(qs, r[rb * TILE_R..(rb + 1) * TILE_R].try_into().unwrap(), pw, &mut tile);
                for (b, row) in best.iter_mut().zip(&tile) {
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

/// Reference dot product in the kernel's order.
///
/// Lane `l` accumulates `a[d] * b[d]` for `d = l, l + 16, ...` with fused multiply-adds
/// from 0; the 16 lanes are summed as `s8[l] = x[l] + x[l + 8]`, `s4[l] = s8[l] + s8[l + 4]`,
/// `s2[l] = s4[l] + s4[l + 2]`, `s2[0] + s2[1]`.
pub fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    for (d, (x, y)) in a.iter().zip(b).enumerate() {
        acc[d % LANES] = x.mul_add(*y, acc[d % LANES]);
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

/// Dot products of `TILE_Q` packed query rows with `TILE_R` packed reference rows
/// (`pw` a multiple of [`LANES`]), kept in `TILE_Q * TILE_R` lane accumulators.
#[inline(always)]
fn tile_generic(q: &[&[f32]; TILE_Q], r: &[&[f32]; TILE_R], pw: usize, out: &mut [[f32; TILE_R]; TILE_Q]) {
    let steps = pw / LANES;
    // Rows as `steps` lane vectors each, so the loop below indexes without bounds checks.
    let qs: [&[[f32; LANES]]; TILE_Q] = q.map(|row| &row.as_chunks::<LANES>().0[..steps]);
    let rs: [&[[f32; LANES]]; TILE_R] = r.map(|row| &row.as_chunks::<LANES>().0[..steps]);
    let mut acc = [[[0.0f32; LANES]; TILE_R]; TILE_Q];
    for d in 0..steps {
        for qi in 0..TILE_Q {
            let a = &qs[qi][d];
            for ri in 0..TILE_R {
                let b = &rs[ri][d];
                for l in 0..LANES {
                    acc[qi][ri][l] = a[l].mul_add(b[l], acc[qi][ri][l]);
                }
            }
        }
    }
    for qi in 0..TILE_Q {
        for ri in 0..TILE_R {
            out[qi][ri] = reduce_lanes(&acc[qi][ri]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grouping::Strategy as Grouping;
    use proptest::prelude::*;

    fn bx(x: f32, y: f32, dx: f32, dy: f32, yaw: f32) -> Box3d {
        Box3d { x, y, z: 0.0, dx, dy, dz: 1.5, yaw }
    }

    #[allow(clippy::too_many_arguments)]
    fn run(lb: &[Box3d], cb: &[Box3d], lf: &[f32], cf: &[f32], w: usize, ll: &[i64], cl: &[i64], thr: f32, s: Grouping) -> Result<Matches> {
        let lidar = Instances { boxes: lb, features: lf, width: w, labels: ll };
        let camera = Instances { boxes: cb, features: cf, width: w, labels: cl };
        match_instances(&lidar, &camera, thr, &GroupTable::from_strategy(s))
    }

    /// First argmax of every row of a row-major matrix (the reference for `best_camera`).
    fn row_argmax(iou: &[f32], m: usize) -> Vec<(usize, f32)> {
        iou.chunks_exact(m).map(|row| row.iter().enumerate().fold((0, row[0]), |b, (j, &v)| if v > b.1 { (j, v) } else { b })).collect()
    }

    #[test]
    fn finiteness_scan_finds_every_non_finite_value() {
        let mut v = vec![1.5f32; 1000];
        v[999] = f32::MAX;
        v[0] = -f32::MIN_POSITIVE / 2.0; // subnormal
        assert!(all_finite(&v) && all_finite_generic(&v) && all_finite(&[]));
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -f32::NAN] {
            for at in [0, 17, 998, 999] {
                let mut w = v.clone();
                w[at] = bad;
                assert!(!all_finite(&w) && !all_finite_generic(&w), "{bad} at {at}");
            }
        }
    }

    #[test]
    fn stage1_conflicts_ties_and_threshold() {
        // Rows: lidar 0..5, columns: camera 0..3.
        #[rustfmt::skip]
        let iou = [
            0.8, 0.8, 0.0, // tie -> column 0
            0.9, 0.1, 0.0, // also column 0 with higher IoU: wins it, lidar 0 gets nothing
            0.0, 0.0, 0.75,
            0.0, 0.0, 0.75, // tie on column 2: lowest lidar (2) wins
            0.0, 0.69, 0.0, // below threshold
        ];
        let best = row_argmax(&iou, 3);
        assert_eq!(best[0], (0, 0.8));
        assert_eq!(lidar_dominant_pairs(&best, 3, 0.7), vec![(1, 0, 0.9), (2, 2, 0.75)]);
        assert!(lidar_dominant_pairs(&[], 3, 0.7).is_empty());
        // All-zero rows match column 0 only when the threshold allows it; NaN never.
        assert_eq!(lidar_dominant_pairs(&[(0, 0.0)], 2, 0.0), vec![(0, 0, 0.0)]);
        assert!(lidar_dominant_pairs(&[(1, f32::NAN)], 2, 0.0).is_empty());
    }

    #[test]
    fn hand_built_scene() {
        // Two easy pairs (identical boxes), one unmatched camera and one unmatched lidar.
        let lb = [bx(0.0, 0.0, 4.0, 2.0, 0.0), bx(20.0, 0.0, 4.0, 2.0, 0.5), bx(-30.0, 5.0, 1.0, 1.0, 0.0)];
        let cb = [bx(20.0, 0.0, 4.0, 2.0, 0.5), bx(40.0, 40.0, 4.0, 2.0, 0.0), bx(0.0, 0.0, 4.0, 2.0, 0.0)];
        let lf = [1.0, 0.0, 0.0, 1.0, 0.2, 0.9];
        let cf = [1.0, 0.0, 0.3, 0.8, 0.0, 1.0];
        let m = run(&lb, &cb, &lf, &cf, 2, &[0, 0, 0], &[0, 0, 0], 0.7, Grouping::None).unwrap();
        assert_eq!(m.eip, vec![[0, 2], [1, 0]]);
        assert!(m.eip_iou.iter().all(|v| (v - 1.0).abs() < 1e-5));
        // camera 1 (0.3, 0.8): dots with EIP cameras 2 (0, 1) -> 0.8 and 0 (1, 0) -> 0.3.
        assert_eq!(m.c_hip, vec![[1, 0]]);
        assert!((m.c_hip_similarity[0] - 0.8).abs() < 1e-6);
        // lidar 2 (0.2, 0.9): dots with EIP lidars 0 (1, 0) -> 0.2 and 1 (0, 1) -> 0.9.
        assert_eq!(m.l_hip, vec![[2, 0]]);
        // CBGS with lidar 2 a pedestrian and camera 1 a car: the L-HIP row is dropped.
        let m = run(&lb, &cb, &lf, &cf, 2, &[0, 0, 8], &[0, 0, 0], 0.7, Grouping::Cbgs).unwrap();
        assert!(m.l_hip.is_empty());
        assert_eq!(m.c_hip, vec![[1, 0]]);
        // Different groups on an EIP: the pair goes, both ends become hard.
        let m = run(&lb, &cb, &lf, &cf, 2, &[0, 3, 0], &[0, 0, 0], 0.7, Grouping::Cbgs).unwrap();
        assert_eq!(m.eip, vec![[0, 2]]);
        assert_eq!(m.c_hip, vec![[0, 0], [1, 0]]);
        // Lidar 1 (bus) and 2 (car) both resemble EIP lidar 0, whose camera 2 is a car.
        assert_eq!(m.l_hip, vec![[2, 2]]);
    }

    #[test]
    fn validation_names_arguments() {
        let b = [bx(0.0, 0.0, 1.0, 1.0, 0.0)];
        let e = |r: Result<Matches>| r.unwrap_err().to_string();
        assert!(e(run(&b, &b, &[1.0], &[1.0, 2.0], 1, &[0], &[0], 0.7, Grouping::Cbgs)).starts_with("camera_features:"));
        assert!(e(run(&b, &b, &[1.0], &[1.0], 1, &[0, 1], &[0], 0.7, Grouping::Cbgs)).starts_with("lidar_labels:"));
        assert!(e(run(&b, &b, &[1.0], &[1.0], 1, &[0], &[12], 0.7, Grouping::Cbgs)).starts_with("camera_labels:"));
        assert!(e(run(&b, &b, &[f32::NAN], &[1.0], 1, &[0], &[0], 0.7, Grouping::Cbgs)).starts_with("lidar_features:"));
        assert!(e(run(&b, &b, &[1.0], &[1.0], 1, &[0], &[0], f32::NAN, Grouping::Cbgs)).starts_with("iou_threshold:"));
        let nan_box = [bx(f32::INFINITY, 0.0, 1.0, 1.0, 0.0)];
        assert!(e(run(&nan_box, &b, &[1.0], &[1.0], 1, &[0], &[0], 0.7, Grouping::Cbgs)).starts_with("lidar_boxes:"));
        // Zero-width features: all dot products 0, the first EIP instance wins.
        let two = [bx(0.0, 0.0, 1.0, 1.0, 0.0), bx(9.0, 0.0, 1.0, 1.0, 0.0)];
        let m = run(&two, &two[..1], &[], &[], 0, &[0, 0], &[0], 0.7, Grouping::Cbgs).unwrap();
        assert_eq!((m.eip, m.l_hip, m.l_hip_similarity), (vec![[0, 0]], vec![[1, 0]], vec![0.0]));
        let m = run(&[], &[], &[], &[], 3, &[], &[], 0.7, Grouping::Cbgs).unwrap();
        assert_eq!(m, Matches::default());
    }

    #[test]
    fn best_camera_equals_dense_argmax() {
        // Boxes on a 6 m lattice with sizes up to 8 m: many overlaps, rotations, exact copies.
        let boxes: Vec<Box3d> = (0..60)
            .map(|i| {
                let f = i as f32;
                bx((i % 8) as f32 * 6.0 - 20.0, (i / 8) as f32 * 5.0 - 15.0, 1.0 + (f * 0.7) % 7.0, 1.0 + (f * 1.3) % 3.0, f * 0.37)
            })
            .collect();
        let (a, b) = (&boxes[..40], &boxes[20..]);
        let dense = iou::iou_bev_matrix(a, b);
        assert!(dense.iter().filter(|&&v| v > 0.0).count() > 10, "the scene must have overlaps");
        let bits = |v: Vec<(usize, f32)>| v.into_iter().map(|(j, x)| (j, x.to_bits())).collect::<Vec<_>>();
        assert_eq!(bits(best_camera(a, b)), bits(row_argmax(&dense, b.len())));
        // Unit squares touching at an edge or a corner (IoU 0), and a duplicated camera box (a tie).
        let touch = [bx(0.0, 0.0, 1.0, 1.0, 0.0), bx(1.0, 0.0, 1.0, 1.0, 0.0), bx(1.0, 1.0, 1.0, 1.0, 0.0), bx(1.0, 1.0, 1.0, 1.0, 0.0)];
        assert_eq!(bits(best_camera(&touch, &touch)), bits(row_argmax(&iou::iou_bev_matrix(&touch, &touch), 4)));
        assert_eq!(best_camera(&touch, &touch)[3].0, 2);
        assert!(best_camera(&touch, &[]).is_empty());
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
        let got = most_similar_with(&features, width, &queries, &refs, false);
        assert_eq!(got, most_similar_with(&features, width, &queries, &refs, true));
        let row = |i: usize| &features[i * width..(i + 1) * width];
        for (&q, &(t, v)) in queries.iter().zip(&got) {
            let dots: Vec<f32> = refs.iter().map(|&r| dot_lanes(row(q), row(r))).collect();
            let first = dots.iter().position(|&d| d == dots.iter().cloned().fold(f32::MIN, f32::max)).unwrap();
            assert_eq!((t, v.to_bits()), (first, dots[first].to_bits()), "query {q}");
            assert_ne!(t, 40, "ref 340 duplicates ref 310 (t = 10), which comes first");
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
        let got = most_similar_with(&features, width, &queries, &refs, false);
        assert_eq!(got, most_similar_with(&features, width, &queries, &refs, true), "threads change nothing");
        let row = |i: usize| &features[i * width..(i + 1) * width];
        for (&q, &(t, v)) in queries.iter().zip(&got) {
            let dots: Vec<f32> = refs.iter().map(|&r| dot_lanes(row(q), row(r))).collect();
            let first = dots.iter().position(|&d| d == dots.iter().cloned().fold(f32::MIN, f32::max)).unwrap();
            assert_eq!((t, v.to_bits()), (first, dots[first].to_bits()));
        }
        assert_eq!(got[5].0, 3, "query 6 ties refs 8 (t = 3) and 6 (t = 4)");
        // The portable kernel gives the same bits as the detected one.
        let pw = width.div_ceil(LANES) * LANES;
        let padded = pad_rows(&features, width, pw);
        let row_p = |i: usize| &padded[i * pw..(i + 1) * pw];
        let (q, r): ([&[f32]; TILE_Q], [&[f32]; TILE_R]) =
            (std::array::from_fn(|i| row_p(queries[i])), std::array::from_fn(|i| row_p(refs[i])));
        let (mut a, mut b) = ([(0, 0.0); TILE_Q], [(0, 0.0); TILE_Q]);
        scan_chunk_with(&q, &r, TILE_R, pw, 1, &mut a, tile_generic);
        scan_chunk(&q, &r, TILE_R, pw, 1, &mut b);
        assert_eq!(a, b);
        // A width that needs no padding takes the rows in place: the same values.
        let wide: Vec<f32> = (0..n * 32).map(|i| ((i * 31 % 17) as f32 - 8.0) / 3.0).collect();
        for (&qq, &(t, v)) in queries.iter().zip(&most_similar_with(&wide, 32, &queries, &refs, false)) {
            let dots: Vec<f32> = refs.iter().map(|&rr| dot_lanes(&wide[qq * 32..(qq + 1) * 32], &wide[rr * 32..(rr + 1) * 32])).collect();
            assert_eq!(v.to_bits(), dots[t].to_bits());
            assert!(dots[..t].iter().all(|&d| d < v) && dots.iter().all(|&d| d <= v));
        }
    }

    #[allow(clippy::type_complexity)]
    fn scene() -> impl Strategy<Value = (Vec<Box3d>, Vec<Box3d>, Vec<f32>, Vec<f32>, Vec<i64>, Vec<i64>)> {
        let boxes = |n| {
            prop::collection::vec(
                (0..6u8, 0..6u8, 1..4u8, 0..3u8).prop_map(|(x, y, d, r)| bx(x as f32 * 2.0, y as f32 * 2.0, d as f32, 2.0, r as f32 * 0.4)),
                n,
            )
        };
        (0..12usize, 0..12usize).prop_flat_map(move |(nl, nc)| {
            (
                boxes(nl),
                boxes(nc),
                prop::collection::vec(-2i8..3, nl * 3).prop_map(|v| v.into_iter().map(f32::from).collect()),
                prop::collection::vec(-2i8..3, nc * 3).prop_map(|v| v.into_iter().map(f32::from).collect()),
                prop::collection::vec(0i64..10, nl),
                prop::collection::vec(0i64..10, nc),
            )
        })
    }

    proptest! {
        #[test]
        fn invariants((lb, cb, lf, cf, ll, cl) in scene(), thr in 0.0f32..1.0) {
            use Grouping as S;
            let m = run(&lb, &cb, &lf, &cf, 3, &ll, &cl, thr, S::Cbgs).unwrap();
            let g = S::Cbgs.table();
            // EIP: sorted by lidar, each camera at most once, IoU >= threshold, same group.
            prop_assert!(m.eip.windows(2).all(|w| w[0][0] < w[1][0]));
            let mut cams: Vec<usize> = m.eip.iter().map(|p| p[1]).collect();
            cams.sort_unstable();
            prop_assert!(cams.windows(2).all(|w| w[0] != w[1]));
            for (p, v) in m.eip.iter().zip(&m.eip_iou) {
                prop_assert!(*v >= thr && g[ll[p[0]] as usize] == g[cl[p[1]] as usize]);
            }
            // HIPs: unmatched query, matched partner, same group, sorted.
            prop_assert!(m.c_hip.windows(2).all(|w| w[0][0] < w[1][0]));
            prop_assert!(m.l_hip.windows(2).all(|w| w[0][0] < w[1][0]));
            for p in &m.c_hip {
                prop_assert!(!cams.contains(&p[0]) && m.eip.iter().any(|e| e[0] == p[1]));
                prop_assert_eq!(g[cl[p[0]] as usize], g[ll[p[1]] as usize]);
            }
            for p in &m.l_hip {
                prop_assert!(!m.eip.iter().any(|e| e[0] == p[0]) && cams.contains(&p[1]));
                prop_assert_eq!(g[ll[p[0]] as usize], g[cl[p[1]] as usize]);
            }
            if m.eip.is_empty() {
                prop_assert!(m.c_hip.is_empty() && m.l_hip.is_empty());
            }
            if !cb.is_empty() {
                let dense = row_argmax(&iou::iou_bev_matrix(&lb, &cb), cb.len());
                prop_assert_eq!(best_camera(&lb, &cb), dense);
            }
            // Strategy (c) filters nothing: every unmatched instance gets a HIP.
            let none = run(&lb, &cb, &lf, &cf, 3, &ll, &cl, thr, S::None).unwrap();
            if !none.eip.is_empty() {
                prop_assert_eq!(none.c_hip.len() + none.eip.len(), cb.len());
                prop_assert_eq!(none.l_hip.len() + none.eip.len(), lb.len());
            }
        }
    }
}
