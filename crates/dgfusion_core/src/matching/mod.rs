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
//! result is the same for any number of threads and on every SIMD path with FMA (see
//! [`crate::simd`]: the generic x86_64 path rounds products first).
//!
//! Modules: `instances` (inputs and their checks), `sweep` (stage 1's IoU argmax),
//! `similarity` (stage 2's dot-product argmax); the pairing rules are here.

mod instances;
mod similarity;
mod sweep;

pub use instances::{ArgumentNames, Instances, CAMERA_ARGUMENTS, LIDAR_ARGUMENTS};
pub use similarity::{dot_lanes, most_similar, LANES};
pub use sweep::best_camera;

use crate::error::{Error, Result};
use crate::grouping::GroupTable;
use crate::simd::{self, Path};
use crate::threads;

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
    match_instances_on(simd::path(), lidar, camera, iou_threshold, groups)
}

/// [`match_instances`] with its kernels on `path` (see [`crate::simd`]).
pub fn match_instances_on(path: Path, lidar: &Instances, camera: &Instances, iou_threshold: f32, groups: &GroupTable) -> Result<Matches> {
    lidar.validate_on(path, LIDAR_ARGUMENTS)?;
    camera.validate_on(path, CAMERA_ARGUMENTS)?;
    if iou_threshold.is_nan() {
        return Err(Error::invalid("iou_threshold", "is NaN"));
    }
    let lidar_groups = groups.groups_of(LIDAR_ARGUMENTS.labels, lidar.labels)?;
    let camera_groups = groups.groups_of(CAMERA_ARGUMENTS.labels, camera.labels)?;

    let candidates =
        lidar_dominant_pairs(&sweep::best_camera_above(path, lidar.boxes, camera.boxes, iou_threshold), camera.len(), iou_threshold);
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

    // C-HIP: unmatched camera instances against the EIP camera instances; L-HIP:
    // unmatched LiDAR instances against the EIP LiDAR instances. The two scans are
    // independent: with more than one thread they run at once.
    let camera_unmatched = unmatched(camera.len(), &eip_camera);
    let lidar_unmatched = unmatched(lidar.len(), &eip_lidar);
    let camera_scan = || similarity::most_similar_on(path, camera.features, camera.width, &camera_unmatched, &eip_camera);
    let lidar_scan = || similarity::most_similar_on(path, lidar.features, lidar.width, &lidar_unmatched, &eip_lidar);
    let work = |unmatched: &[usize], width: usize| unmatched.len() * easy.len() * width;
    let (camera_best, lidar_best) =
        if threads::get_num_threads() > 1 && work(&camera_unmatched, camera.width).min(work(&lidar_unmatched, lidar.width)) >= JOIN_WORK {
            threads::install(|| rayon::join(camera_scan, lidar_scan))
        } else {
            (camera_scan(), lidar_scan())
        };
    for (k, (t, sim)) in camera_unmatched.iter().zip(camera_best) {
        let l = eip_lidar[t];
        if camera_groups[*k] == lidar_groups[l] {
            out.c_hip.push([*k, l]);
            out.c_hip_similarity.push(sim);
        }
    }
    for (i, (t, sim)) in lidar_unmatched.iter().zip(lidar_best) {
        let c = eip_camera[t];
        if lidar_groups[*i] == camera_groups[c] {
            out.l_hip.push([*i, c]);
            out.l_hip_similarity.push(sim);
        }
    }
    Ok(out)
}

/// Multiply-adds each of the two stage-2 scans needs before they run on two threads at
/// once (about 30 µs each on one core; waking a second thread costs a few µs).
const JOIN_WORK: usize = 1 << 20;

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

#[cfg(test)]
mod tests {
    use super::sweep::tests::{bx, row_argmax};
    use super::*;
    use crate::boxes::Box3d;
    use crate::grouping::Strategy as Grouping;
    use crate::iou;
    use proptest::prelude::*;

    #[allow(clippy::too_many_arguments)]
    fn run(lb: &[Box3d], cb: &[Box3d], lf: &[f32], cf: &[f32], w: usize, ll: &[i64], cl: &[i64], thr: f32, s: Grouping) -> Result<Matches> {
        let lidar = Instances { boxes: lb, features: lf, width: w, labels: ll };
        let camera = Instances { boxes: cb, features: cf, width: w, labels: cl };
        match_instances(&lidar, &camera, thr, &GroupTable::from_strategy(s))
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
            // Integer features: exact dot products, so every path gives the same matches.
            for path in simd::available() {
                let (lidar, camera) = (Instances { boxes: &lb, features: &lf, width: 3, labels: &ll }, Instances { boxes: &cb, features: &cf, width: 3, labels: &cl });
                prop_assert_eq!(&match_instances_on(path, &lidar, &camera, thr, &GroupTable::from_strategy(S::Cbgs)).unwrap(), &m, "{}", path);
            }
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
