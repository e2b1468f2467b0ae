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

use rayon::prelude::*;

use crate::boxes::Box3d;
use crate::error::{Error, Result};
use crate::grouping::GroupTable;
use crate::iou::iou_bev_matrix;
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
pub const LIDAR_ARGUMENTS: ArgumentNames =
    ArgumentNames { boxes: "lidar_boxes", features: "lidar_features", labels: "lidar_labels" };
/// The names of `match_instances`' camera arguments.
pub const CAMERA_ARGUMENTS: ArgumentNames =
    ArgumentNames { boxes: "camera_boxes", features: "camera_features", labels: "camera_labels" };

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
                format!("expected {n} rows of width {} ({} values, one per box of {}), got {} values", self.width, n * self.width, names.boxes, self.features.len()),
            ));
        }
        if self.labels.len() != n {
            return Err(Error::invalid(names.labels, format!("expected {n} labels (one per box of {}), got {}", names.boxes, self.labels.len())));
        }
        let finite = |b: &Box3d| [b.x, b.y, b.dx, b.dy, b.yaw].iter().all(|v| v.is_finite());
        if let Some(i) = self.boxes.iter().position(|b| !finite(b)) {
            return Err(Error::invalid(names.boxes, format!("box {i} has a non-finite BEV value")));
        }
        if let Some(p) = self.features.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(names.features, format!("row {} has a non-finite value", p / self.width.max(1))));
        }
        Ok(())
    }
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

    let iou = iou_bev_matrix(lidar.boxes, camera.boxes);
    let candidates = lidar_dominant_pairs(&iou, lidar.len(), camera.len(), iou_threshold);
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

/// Stage 1 before the group filter, on a row-major `(n_lidar, n_camera)` IoU matrix.
///
/// Returns `(lidar, camera, iou)` sorted by LiDAR index: each LiDAR row's first
/// argmax column, kept when `iou >= threshold`, and for a column kept by several rows
/// only the row of highest IoU (ties: lowest row). NaN entries never win.
pub fn lidar_dominant_pairs(iou: &[f32], n_lidar: usize, n_camera: usize, threshold: f32) -> Vec<(usize, usize, f32)> {
    debug_assert_eq!(iou.len(), n_lidar * n_camera);
    if n_camera == 0 {
        return Vec::new();
    }
    // owner[j] = (lidar, iou) of the current winner of camera column j.
    let mut owner: Vec<Option<(usize, f32)>> = vec![None; n_camera];
    for (i, row) in iou.chunks_exact(n_camera).enumerate() {
        let mut best: Option<(usize, f32)> = None;
        for (j, &v) in row.iter().enumerate() {
            if !v.is_nan() && best.is_none_or(|(_, b)| v > b) {
                best = Some((j, v));
            }
        }
        let Some((j, v)) = best else { continue };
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
/// Above this many multiply-adds the queries are split across threads.
const PARALLEL_WORK: usize = 1 << 22;

/// `(t, dot)` per query: the first `t` maximising `<features[queries[q]], features[refs[t]]>`.
///
/// `refs` must not be empty. Dot products follow [`dot_lanes`].
pub fn most_similar(features: &[f32], width: usize, queries: &[usize], refs: &[usize]) -> Vec<(usize, f32)> {
    assert!(!refs.is_empty(), "most_similar needs at least one reference row");
    let parallel = queries.len() * refs.len() * width >= PARALLEL_WORK;
    let dots = dot_matrix(features, width, queries, refs, parallel);
    dots.chunks_exact(refs.len())
        .map(|row| {
            let mut best = (0, row[0]);
            for (t, &v) in row.iter().enumerate().skip(1) {
                // `>` keeps the first maximum and never picks NaN (from inf - inf) over a number.
                if v > best.1 || (best.1.is_nan() && !v.is_nan()) {
                    best = (t, v);
                }
            }
            best
        })
        .collect()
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

/// Copies `rows` of `features` into a zero-padded `(ceil(len/tile)*tile, padded_width)` block.
fn pack(features: &[f32], width: usize, rows: &[usize], tile: usize, padded_width: usize) -> Vec<f32> {
    let n = rows.len().div_ceil(tile) * tile;
    let mut out = vec![0.0f32; n * padded_width];
    for (dst, &r) in out.chunks_exact_mut(padded_width).zip(rows) {
        dst[..width].copy_from_slice(&features[r * width..(r + 1) * width]);
    }
    out
}

/// Row-major `(queries.len(), refs.len())` dot products in the order of [`dot_lanes`]
/// (zero padding adds exact zeros, so it does not change the sums).
fn dot_matrix(features: &[f32], width: usize, queries: &[usize], refs: &[usize], parallel: bool) -> Vec<f32> {
    let (nq, nr) = (queries.len(), refs.len());
    let mut out = vec![0.0f32; nq * nr];
    if nq == 0 || nr == 0 {
        return out;
    }
    let pw = width.div_ceil(LANES).max(1) * LANES;
    let q = pack(features, width, queries, TILE_Q, pw);
    let r = pack(features, width, refs, TILE_R, pw);
    let nr_pad = r.len() / pw;
    let kernel = tile_kernel();
    let work = |(qb, out_rows): (usize, &mut [f32])| {
        let qs = &q[qb * TILE_Q * pw..(qb + 1) * TILE_Q * pw];
        let mut tile = [[0.0f32; TILE_R]; TILE_Q];
        for rb in 0..nr_pad / TILE_R {
            kernel(qs, &r[rb * TILE_R * pw..(rb + 1) * TILE_R * pw], pw, &mut tile);
            for (qi, row) in out_rows.chunks_exact_mut(nr).enumerate() {
                for (ri, v) in tile[qi].iter().enumerate() {
                    if let Some(o) = row.get_mut(rb * TILE_R + ri) {
                        *o = *v;
                    }
                }
            }
        }
    };
    if parallel {
        threads::install(|| out.par_chunks_mut(TILE_Q * nr).enumerate().for_each(work));
    } else {
        out.chunks_mut(TILE_Q * nr).enumerate().for_each(work);
    }
    out
}

type TileKernel = fn(&[f32], &[f32], usize, &mut [[f32; TILE_R]; TILE_Q]);

/// The fastest tile kernel this CPU runs; all give identical results.
fn tile_kernel() -> TileKernel {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the feature was detected at run time.
            return |q, r, pw, out| unsafe { tile_avx512(q, r, pw, out) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the features were detected at run time.
            return |q, r, pw, out| unsafe { tile_avx2(q, r, pw, out) };
        }
    }
    tile_generic
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512(q: &[f32], r: &[f32], pw: usize, out: &mut [[f32; TILE_R]; TILE_Q]) {
    tile_generic(q, r, pw, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2(q: &[f32], r: &[f32], pw: usize, out: &mut [[f32; TILE_R]; TILE_Q]) {
    tile_generic(q, r, pw, out)
}

/// Dot products of `TILE_Q` packed query rows with `TILE_R` packed reference rows
/// (`pw` a multiple of [`LANES`]), kept in `TILE_Q * TILE_R` lane accumulators.
#[inline(always)]
fn tile_generic(q: &[f32], r: &[f32], pw: usize, out: &mut [[f32; TILE_R]; TILE_Q]) {
    let mut acc = [[[0.0f32; LANES]; TILE_R]; TILE_Q];
    for d in (0..pw).step_by(LANES) {
        let rv: [&[f32; LANES]; TILE_R] = std::array::from_fn(|ri| r[ri * pw + d..ri * pw + d + LANES].try_into().unwrap());
        for qi in 0..TILE_Q {
            let qv: &[f32; LANES] = q[qi * pw + d..qi * pw + d + LANES].try_into().unwrap();
            for ri in 0..TILE_R {
                for l in 0..LANES {
                    acc[qi][ri][l] = qv[l].mul_add(rv[ri][l], acc[qi][ri][l]);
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

    fn run(lb: &[Box3d], cb: &[Box3d], lf: &[f32], cf: &[f32], w: usize, ll: &[i64], cl: &[i64], thr: f32, s: Grouping) -> Result<Matches> {
        let lidar = Instances { boxes: lb, features: lf, width: w, labels: ll };
        let camera = Instances { boxes: cb, features: cf, width: w, labels: cl };
        match_instances(&lidar, &camera, thr, &GroupTable::from_strategy(s))
    }

    #[test]
    fn stage1_conflicts_ties_and_threshold() {
        // Rows: lidar 0..4, columns: camera 0..3.
        #[rustfmt::skip]
        let iou = [
            0.8, 0.8, 0.0, // tie -> column 0
            0.9, 0.1, 0.0, // also column 0 with higher IoU: wins it, lidar 0 gets nothing
            0.0, 0.0, 0.75,
            0.0, 0.0, 0.75, // tie on column 2: lowest lidar (2) wins
            0.0, 0.69, 0.0, // below threshold
        ];
        let pairs = lidar_dominant_pairs(&iou, 5, 3, 0.7);
        assert_eq!(pairs, vec![(1, 0, 0.9), (2, 2, 0.75)]);
        assert!(lidar_dominant_pairs(&[], 0, 3, 0.7).is_empty());
        assert!(lidar_dominant_pairs(&[], 4, 0, 0.7).is_empty());
        // NaN never wins; all-zero rows match column 0 only when the threshold allows it.
        assert_eq!(lidar_dominant_pairs(&[f32::NAN, 0.8], 1, 2, 0.7), vec![(0, 1, 0.8)]);
        assert_eq!(lidar_dominant_pairs(&[0.0, 0.0], 1, 2, 0.0), vec![(0, 0, 0.0)]);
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
        let m = run(&[], &[], &[], &[], 3, &[], &[], 0.7, Grouping::Cbgs).unwrap();
        assert_eq!(m, Matches::default());
    }

    #[test]
    fn dot_matrix_matches_reference_order() {
        let width = 37;
        let n = 11;
        let features: Vec<f32> = (0..n * width).map(|i| ((i * 7919 % 113) as f32 - 56.0) / 17.0).collect();
        let queries = [3, 0, 10, 4, 4];
        let refs = [1, 2, 5, 6, 7, 8, 9];
        let got = dot_matrix(&features, width, &queries, &refs, false);
        // Threads split the query tiles only: the same bits.
        assert_eq!(got, dot_matrix(&features, width, &queries, &refs, true));
        for (qi, &q) in queries.iter().enumerate() {
            for (ri, &r) in refs.iter().enumerate() {
                let want = dot_lanes(&features[q * width..(q + 1) * width], &features[r * width..(r + 1) * width]);
                assert_eq!(got[qi * refs.len() + ri].to_bits(), want.to_bits());
            }
        }
        // The portable kernel gives the same bits as the detected one.
        let pw = width.div_ceil(LANES) * LANES;
        let q = pack(&features, width, &queries[..4], TILE_Q, pw);
        let r = pack(&features, width, &refs[..4], TILE_R, pw);
        let (mut a, mut b) = ([[0.0; TILE_R]; TILE_Q], [[0.0; TILE_R]; TILE_Q]);
        tile_generic(&q, &r, pw, &mut a);
        tile_kernel()(&q, &r, pw, &mut b);
        assert_eq!(a, b);
    }

    fn scene() -> impl Strategy<Value = (Vec<Box3d>, Vec<Box3d>, Vec<f32>, Vec<f32>, Vec<i64>, Vec<i64>)> {
        let boxes = |n| prop::collection::vec((0..6u8, 0..6u8, 1..4u8, 0..3u8).prop_map(|(x, y, d, r)| bx(x as f32 * 2.0, y as f32 * 2.0, d as f32, 2.0, r as f32 * 0.4)), n);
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
            // Strategy (c) filters nothing: every unmatched instance gets a HIP.
            let none = run(&lb, &cb, &lf, &cf, 3, &ll, &cl, thr, S::None).unwrap();
            if !none.eip.is_empty() {
                prop_assert_eq!(none.c_hip.len() + none.eip.len(), cb.len());
                prop_assert_eq!(none.l_hip.len() + none.eip.len(), lb.len());
            }
        }
    }
}
