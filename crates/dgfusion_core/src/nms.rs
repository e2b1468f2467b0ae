//! Greedy non-maximum suppression: rotated BEV boxes and CenterPoint's circle NMS.
//!
//! Both visit candidates by descending score (a stable sort, so equal scores keep
//! input order) and return the kept input indices in visiting order. Single
//! threaded: 1000 boxes take well under a millisecond, and the result depends on
//! the visiting order anyway.

use crate::boxes::Box3d;
use crate::error::{Error, Result};
use crate::iou::{iou_rect_f64, prepare};

/// Indices of `scores` by descending score, stable on ties, cut to `pre_max_size`.
fn order(scores: &[f32], pre_max_size: Option<usize>) -> Result<Vec<usize>> {
    if scores.iter().any(|s| s.is_nan()) {
        return Err(Error::invalid("scores", "expected no NaN scores"));
    }
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].partial_cmp(&scores[a]).expect("NaN rejected above"));
    if let Some(k) = pre_max_size {
        idx.truncate(k);
    }
    Ok(idx)
}

fn check_lengths(argument: &'static str, n: usize, scores: &[f32]) -> Result<()> {
    if n != scores.len() {
        return Err(Error::invalid("scores", format!("expected one score per row of {argument} ({n}), got {}", scores.len())));
    }
    Ok(())
}

/// Shared greedy loop: `overlaps(kept, candidate)` says whether `kept` suppresses `candidate`.
fn greedy(order: &[usize], post_max_size: Option<usize>, overlaps: impl Fn(usize, usize) -> bool) -> Vec<i64> {
    let limit = post_max_size.unwrap_or(usize::MAX);
    let mut kept: Vec<usize> = Vec::new();
    for &i in order {
        if kept.len() >= limit {
            break;
        }
        if !kept.iter().any(|&k| overlaps(k, i)) {
            kept.push(i);
        }
    }
    kept.into_iter().map(|i| i as i64).collect()
}

/// Rotated BEV NMS: a box is suppressed when its IoU with a kept box is `> iou_threshold`
/// (compared in `f64`, so an IoU just above the threshold is not rounded down to it).
///
/// `pre_max_size` keeps only the best candidates before suppression,
/// `post_max_size` stops after that many boxes are kept.
pub fn nms_bev(
    boxes: &[Box3d],
    scores: &[f32],
    iou_threshold: f64,
    pre_max_size: Option<usize>,
    post_max_size: Option<usize>,
) -> Result<Vec<i64>> {
    check_lengths("boxes", boxes.len(), scores)?;
    if iou_threshold.is_nan() {
        return Err(Error::invalid("iou_threshold", "expected a number, got NaN"));
    }
    let order = order(scores, pre_max_size)?;
    let rects = prepare(boxes);
    Ok(greedy(&order, post_max_size, |k, i| iou_rect_f64(&rects[k], &rects[i]) > iou_threshold))
}

/// CenterPoint's circle NMS on BEV centres `(N, 2)` row-major: a centre is
/// suppressed when its distance to a kept centre is `<= min_distance` metres
/// (CenterPoint compares the squared distance `<=` its `min_radius`; pass
/// `sqrt(min_radius)` to reproduce its configs). Distances are computed in `f64`.
pub fn circle_nms(centers: &[f32], scores: &[f32], min_distance: f64, post_max_size: Option<usize>) -> Result<Vec<i64>> {
    if !centers.len().is_multiple_of(2) {
        return Err(Error::invalid("centers", "expected (N, 2) centres"));
    }
    check_lengths("centers", centers.len() / 2, scores)?;
    if min_distance.is_nan() || min_distance < 0.0 {
        return Err(Error::invalid("min_distance", format!("expected a distance >= 0, got {min_distance}")));
    }
    let order = order(scores, None)?;
    let limit = min_distance * min_distance;
    Ok(greedy(&order, post_max_size, |k, i| {
        let dx = centers[2 * k] as f64 - centers[2 * i] as f64;
        let dy = centers[2 * k + 1] as f64 - centers[2 * i + 1] as f64;
        dx * dx + dy * dy <= limit
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::iou::BevRect;

    fn bx(x: f32, y: f32, yaw: f32) -> Box3d {
        Box3d { x, y, z: 0.0, dx: 4.0, dy: 2.0, dz: 1.5, yaw }
    }

    /// The textbook formulation: suppress every later box overlapping a kept one.
    fn reference(boxes: &[Box3d], scores: &[f32], thr: f64) -> Vec<i64> {
        let mut idx: Vec<usize> = (0..boxes.len()).collect();
        idx.sort_by(|&a, &b| scores[b].partial_cmp(&scores[a]).unwrap());
        let mut suppressed = vec![false; boxes.len()];
        let mut keep = vec![];
        for (p, &i) in idx.iter().enumerate() {
            if suppressed[i] {
                continue;
            }
            keep.push(i as i64);
            for &j in &idx[p + 1..] {
                if iou_rect_f64(&BevRect::new(&boxes[i]), &BevRect::new(&boxes[j])) > thr {
                    suppressed[j] = true;
                }
            }
        }
        keep
    }

    #[test]
    fn hand_built() {
        let boxes = [bx(0.0, 0.0, 0.0), bx(0.5, 0.0, 0.0), bx(10.0, 0.0, 0.0), bx(0.0, 0.0, 1.57)];
        let scores = [0.9, 0.95, 0.3, 0.95];
        // Order 1, 3 (tie: input order), 0, 2; box 0 overlaps box 1 (IoU 0.78); box 3 is
        // crosswise over box 1 (IoU 4/12).
        assert_eq!(nms_bev(&boxes, &scores, 0.5, None, None).unwrap(), vec![1, 3, 2]);
        assert_eq!(nms_bev(&boxes, &scores, 0.2, None, None).unwrap(), vec![1, 2]);
        assert_eq!(nms_bev(&boxes, &scores, 0.5, Some(2), None).unwrap(), vec![1, 3]);
        assert_eq!(nms_bev(&boxes, &scores, 0.5, None, Some(1)).unwrap(), vec![1]);
        assert!(nms_bev(&boxes, &scores[..3], 0.5, None, None).is_err());
        assert!(nms_bev(&boxes, &[0.1, f32::NAN, 0.2, 0.3], 0.5, None, None).is_err());
        assert!(nms_bev(&[], &[], 0.5, None, None).unwrap().is_empty());
    }

    #[test]
    fn an_iou_just_above_the_threshold_suppresses() {
        // Boxes of length w offset by s along x: IoU (w - s) / (w + s) = 0.5 + 8.8e-9, which
        // rounds to 0.5 in f32 (and would then not be > 0.5).
        let (w, s) = (2.5519319f32, 0.85064393f32);
        let boxes = [Box3d { dx: w, ..bx(0.0, 0.0, 0.0) }, Box3d { dx: w, ..bx(s, 0.0, 0.0) }];
        let exact = (w as f64 - s as f64) / (w as f64 + s as f64);
        assert!(exact > 0.5 && (exact as f32) == 0.5);
        assert_eq!(nms_bev(&boxes, &[0.9, 0.8], 0.5, None, None).unwrap(), vec![0]);
    }

    #[test]
    fn matches_reference() {
        // Deterministic pseudo-random clustered boxes.
        let mut s = 12345u64;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32) / (1u64 << 24) as f32
        };
        let boxes: Vec<Box3d> = (0..300).map(|i| bx((i % 30) as f32 * 3.0 + rnd(), rnd() * 2.0, rnd() * 6.0)).collect();
        let scores: Vec<f32> = (0..300).map(|_| (rnd() * 20.0).round() / 20.0).collect();
        for thr in [0.1, 0.3, 0.7] {
            assert_eq!(nms_bev(&boxes, &scores, thr, None, None).unwrap(), reference(&boxes, &scores, thr));
        }
    }

    #[test]
    fn circle() {
        let centers = [0.0, 0.0, 1.0, 0.0, 3.0, 0.0, 0.0, 2.0];
        let scores = [0.5, 0.9, 0.8, 0.1];
        // Order 1, 2, 0, 3: 2 is 2 m from 1 (kept at 1.5), 0 is 1 m from 1 (suppressed), 3 is sqrt5 from 1.
        assert_eq!(circle_nms(&centers, &scores, 1.5, None).unwrap(), vec![1, 2, 3]);
        // Exactly at the distance: suppressed.
        assert_eq!(circle_nms(&centers, &scores, 2.0, None).unwrap(), vec![1, 3]);
        assert_eq!(circle_nms(&centers, &scores, 0.0, Some(2)).unwrap(), vec![1, 2]);
        assert!(circle_nms(&centers, &scores, -1.0, None).is_err());
        assert!(circle_nms(&centers[..3], &scores, 1.0, None).is_err());
    }
}
