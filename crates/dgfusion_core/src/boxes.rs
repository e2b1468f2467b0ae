//! Box rows as the kernels see them.
//!
//! A box is a row of at least 7 `f32`: `(x, y, z, dx, dy, dz, yaw, ...)`; extra
//! columns (velocities) are ignored by the geometry.

use crate::error::{Error, Result};

/// A 3D box in the project's convention (extra columns dropped).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Box3d {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub dx: f32,
    pub dy: f32,
    pub dz: f32,
    pub yaw: f32,
}

impl Box3d {
    /// Builds a box from the first 7 values of a row.
    pub fn from_row(row: &[f32]) -> Self {
        Box3d { x: row[0], y: row[1], z: row[2], dx: row[3], dy: row[4], dz: row[5], yaw: row[6] }
    }
}

/// Splits a row-major `(n, ncols)` buffer into boxes.
///
/// `argument` names the caller's argument in the error.
pub fn boxes_from_rows(argument: &'static str, data: &[f32], ncols: usize) -> Result<Vec<Box3d>> {
    if ncols < 7 {
        return Err(Error::invalid(argument, format!("expected at least 7 columns (x, y, z, dx, dy, dz, yaw), got {ncols}")));
    }
    if !data.len().is_multiple_of(ncols) {
        return Err(Error::invalid(argument, format!("buffer of {} values is not a multiple of {ncols} columns", data.len())));
    }
    Ok(data.chunks_exact(ncols).map(Box3d::from_row).collect())
}
