//! Bindings of the instance kernels: heatmap peaks, key samples, DIPM matching and the four-neighbour scatter.
//!
//! The Python wrapper `dgfusion.ops.instance` converts and validates shapes; these
//! functions only move arrays across and release the GIL around the kernels. Each
//! body runs in [`guarded`].

use numpy::{Element, PyArray1, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;

use super::guarded;
use crate::boxes::boxes_from_rows;
use crate::error::Error;
use crate::grouping::{GroupTable, Strategy};
use crate::matching::{self, Instances};
use crate::peaks;
use crate::sample::{self, StridedMap};
use crate::scatter::{self, CellPlan, Real};

/// `(N, 2)` int64 array of index pairs.
fn pairs<'py>(py: Python<'py>, rows: Vec<[usize; 2]>) -> PyResult<Bound<'py, PyAny>> {
    let n = rows.len();
    let flat: Vec<i64> = rows.into_iter().flat_map(|[a, b]| [a as i64, b as i64]).collect();
    Ok(PyArray1::from_vec(py, flat).reshape([n, 2])?.into_any())
}

/// A strategy name or an explicit class-to-group sequence.
fn group_table(grouping: &Bound<'_, PyAny>) -> PyResult<GroupTable> {
    if let Ok(name) = grouping.extract::<String>() {
        return Ok(GroupTable::from_strategy(Strategy::parse("grouping", &name)?));
    }
    let groups: Vec<i64> = grouping.extract()?;
    Ok(GroupTable::from_groups("grouping", &groups)?)
}

/// ``(eip, eip_iou, c_hip, c_hip_similarity, l_hip, l_hip_similarity)``.
#[pyfunction]
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
fn match_instances<'py>(
    py: Python<'py>,
    lidar_boxes: PyReadonlyArray2<'py, f32>,
    camera_boxes: PyReadonlyArray2<'py, f32>,
    lidar_features: PyReadonlyArray2<'py, f32>,
    camera_features: PyReadonlyArray2<'py, f32>,
    lidar_labels: PyReadonlyArray1<'py, i64>,
    camera_labels: PyReadonlyArray1<'py, i64>,
    iou_threshold: f32,
    grouping: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    guarded("match_instances", || {
        let table = group_table(grouping)?;
        let lb = boxes_from_rows("lidar_boxes", lidar_boxes.as_slice()?, lidar_boxes.shape()[1])?;
        let cb = boxes_from_rows("camera_boxes", camera_boxes.as_slice()?, camera_boxes.shape()[1])?;
        let lidar = instances(&lb, &lidar_features, &lidar_labels, "lidar_features", "lidar_boxes")?;
        let camera = instances(&cb, &camera_features, &camera_labels, "camera_features", "camera_boxes")?;
        let m = py.detach(|| matching::match_instances(&lidar, &camera, iou_threshold, &table))?;
        Ok((
            pairs(py, m.eip)?,
            PyArray1::from_vec(py, m.eip_iou).into_any(),
            pairs(py, m.c_hip)?,
            PyArray1::from_vec(py, m.c_hip_similarity).into_any(),
            pairs(py, m.l_hip)?,
            PyArray1::from_vec(py, m.l_hip_similarity).into_any(),
        ))
    })
}

/// One modality's instances; `features` must have a row per box (checked here: the
/// kernel compares value counts, and `rows x width` of an empty but very wide array
/// could wrap to a match).
fn instances<'a>(
    boxes: &'a [crate::boxes::Box3d],
    features: &'a PyReadonlyArray2<'_, f32>,
    labels: &'a PyReadonlyArray1<'_, i64>,
    features_name: &'static str,
    boxes_name: &'static str,
) -> PyResult<Instances<'a>> {
    let [rows, width] = [features.shape()[0], features.shape()[1]];
    if rows != boxes.len() {
        return Err(
            Error::invalid(features_name, format!("expected {} rows (one per box of {boxes_name}), got {rows}", boxes.len())).into()
        );
    }
    Ok(Instances { boxes, features: features.as_slice()?, width, labels: labels.as_slice()? })
}

fn plan(rows: &PyReadonlyArray1<'_, f64>, cols: &PyReadonlyArray1<'_, f64>, height: usize, width: usize) -> PyResult<CellPlan> {
    Ok(scatter::cell_plan(rows.as_slice()?, cols.as_slice()?, height, width)?)
}

#[pyfunction]
fn four_neighbour_cell_plan<'py>(
    py: Python<'py>,
    rows: PyReadonlyArray1<'py, f64>,
    cols: PyReadonlyArray1<'py, f64>,
    height: usize,
    width: usize,
) -> PyResult<Bound<'py, PyAny>> {
    guarded("four_neighbour_cell_plan", || {
        let p = plan(&rows, &cols, height, width)?;
        let k = p.cells.len();
        let flat: Vec<i64> = p.cells.into_iter().flatten().collect();
        Ok(PyArray1::from_vec(py, flat).reshape([k, 4])?.into_any())
    })
}

/// Checks that `features` is `(K, C)` for the `K` cells of `rows` and the `C` channels of the map.
fn check_features<T: Element>(features: &PyReadonlyArray2<'_, T>, k: usize, c: usize) -> PyResult<()> {
    let shape = [features.shape()[0], features.shape()[1]];
    if shape != [k, c] {
        return Err(Error::invalid(
            "features",
            format!("expected shape ({k}, {c}) (one row per row/col, the map's channels), got {shape:?}"),
        )
        .into());
    }
    Ok(())
}

/// The scattered map `(C, H, W)`.
type Forward<'py> = Bound<'py, PyAny>;
/// The gradients of `features` `(K, C)` and of `weights` `(K,)`.
type Backward<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>);

fn forward<'py, T: Real + Element>(
    py: Python<'py>,
    bev: PyReadonlyArray3<'py, T>,
    rows: PyReadonlyArray1<'py, f64>,
    cols: PyReadonlyArray1<'py, f64>,
    features: PyReadonlyArray2<'py, T>,
    weights: PyReadonlyArray1<'py, T>,
) -> PyResult<Forward<'py>> {
    let [c, h, w] = [bev.shape()[0], bev.shape()[1], bev.shape()[2]];
    let p = plan(&rows, &cols, h, w)?;
    check_features(&features, p.cells.len(), c)?;
    let (b, f, wt) = (bev.as_slice()?, features.as_slice()?, weights.as_slice()?);
    let out = py.detach(|| scatter::scatter_forward(b, c, &p, f, wt))?;
    super::recycled_array3(py, out, [c, h, w], "bev")
}

fn backward<'py, T: Real + Element>(
    py: Python<'py>,
    grad_out: PyReadonlyArray3<'py, T>,
    rows: PyReadonlyArray1<'py, f64>,
    cols: PyReadonlyArray1<'py, f64>,
    features: PyReadonlyArray2<'py, T>,
    weights: PyReadonlyArray1<'py, T>,
) -> PyResult<Backward<'py>> {
    let [c, h, w] = [grad_out.shape()[0], grad_out.shape()[1], grad_out.shape()[2]];
    let p = plan(&rows, &cols, h, w)?;
    let k = p.cells.len();
    check_features(&features, k, c)?;
    let (g, f, wt) = (grad_out.as_slice()?, features.as_slice()?, weights.as_slice()?);
    let (gf, gw) = py.detach(|| scatter::scatter_backward(g, c, &p, f, wt))?;
    Ok((PyArray1::from_vec(py, gf).reshape([k, c])?.into_any(), PyArray1::from_vec(py, gw).into_any()))
}

/// Binds one scatter direction (`forward` or `backward`, generic over the element type)
/// as `$f32` and `$f64`: pyo3 functions cannot be generic, and the Python wrapper picks
/// the name by dtype. The arguments named here are the Python argument names.
macro_rules! f32_and_f64 {
    ($op:literal, $body:ident($map:ident) -> $ret:ident, $f32:ident, $f64:ident) => {
        f32_and_f64!(@one $op, $body($map) -> $ret, $f32, f32);
        f32_and_f64!(@one $op, $body($map) -> $ret, $f64, f64);
    };
    (@one $op:literal, $body:ident($map:ident) -> $ret:ident, $name:ident, $t:ty) => {
        #[pyfunction]
        fn $name<'py>(
            py: Python<'py>,
            $map: PyReadonlyArray3<'py, $t>,
            rows: PyReadonlyArray1<'py, f64>,
            cols: PyReadonlyArray1<'py, f64>,
            features: PyReadonlyArray2<'py, $t>,
            weights: PyReadonlyArray1<'py, $t>,
        ) -> PyResult<$ret<'py>> {
            guarded($op, || $body(py, $map, rows, cols, features, weights))
        }
    };
}

f32_and_f64!("four_neighbour_scatter", forward(bev) -> Forward, four_neighbour_scatter_f32, four_neighbour_scatter_f64);
f32_and_f64!(
    "four_neighbour_scatter_backward",
    backward(grad_out) -> Backward,
    four_neighbour_scatter_backward_f32,
    four_neighbour_scatter_backward_f64
);

/// ``(logits, channels, cells)``, each ``(len(groups), k')``.
#[pyfunction]
#[allow(clippy::type_complexity)]
fn heatmap_peaks<'py>(
    py: Python<'py>,
    heat: PyReadonlyArray3<'py, f32>,
    groups: Vec<usize>,
    kernel: usize,
    k: usize,
    min_logit: f32,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    guarded("heatmap_peaks", || {
        let [c, h, w] = [heat.shape()[0], heat.shape()[1], heat.shape()[2]];
        // The kernel sums the group sizes and multiplies k by them: they must not wrap.
        let channels = groups.iter().try_fold(0usize, |n, &g| n.checked_add(g));
        if channels != Some(c) {
            return Err(
                Error::invalid("groups", format!("expected channel counts summing to {c} (the maps of heat), got {groups:?}")).into()
            );
        }
        let maps = heat.as_slice()?;
        let p = py.detach(|| peaks::top_peaks(maps, &groups, h, w, kernel, k, min_logit))?;
        let shape = [groups.len(), p.k];
        Ok((
            PyArray1::from_vec(py, p.logits).reshape(shape)?.into_any(),
            PyArray1::from_vec(py, p.channels).reshape(shape)?.into_any(),
            PyArray1::from_vec(py, p.cells).reshape(shape)?.into_any(),
        ))
    })
}

/// ``(M, C)`` samples of ``bev`` (``(C, H, W)``, or ``(H, W, C)`` when ``channels_last``).
#[pyfunction]
fn bilinear_sample<'py>(
    py: Python<'py>,
    bev: PyReadonlyArray3<'py, f32>,
    channels_last: bool,
    rows: PyReadonlyArray1<'py, f64>,
    cols: PyReadonlyArray1<'py, f64>,
) -> PyResult<Bound<'py, PyAny>> {
    guarded("bilinear_sample", || {
        let s = bev.shape();
        let (c, h, w) = if channels_last { (s[2], s[0], s[1]) } else { (s[0], s[1], s[2]) };
        let strides = if channels_last { [1, w * c, c] } else { [h * w, w, 1] };
        let map = StridedMap { values: bev.as_slice()?, channels: c, height: h, width: w, strides };
        let (r, cc) = (rows.as_slice()?, cols.as_slice()?);
        super::check_array_shape::<f32>(&[r.len(), c], "rows")?;
        let out = py.detach(|| sample::bilinear_sample(&map, r, cc))?;
        Ok(PyArray1::from_vec(py, out).reshape([r.len(), c])?.into_any())
    })
}

pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(bilinear_sample, m)?)?;
    m.add_function(wrap_pyfunction!(heatmap_peaks, m)?)?;
    m.add_function(wrap_pyfunction!(match_instances, m)?)?;
    m.add_function(wrap_pyfunction!(four_neighbour_cell_plan, m)?)?;
    m.add_function(wrap_pyfunction!(four_neighbour_scatter_f32, m)?)?;
    m.add_function(wrap_pyfunction!(four_neighbour_scatter_f64, m)?)?;
    m.add_function(wrap_pyfunction!(four_neighbour_scatter_backward_f32, m)?)?;
    m.add_function(wrap_pyfunction!(four_neighbour_scatter_backward_f64, m)?)?;
    Ok(())
}
