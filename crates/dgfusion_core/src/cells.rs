//! Continuous BEV cells `(row, col)` as the kernels take them: cell `(r, c)` covers
//! `[r, r + 1) x [c, c + 1)` (the Python side's `BevGrid.to_cell`).

use crate::error::{Error, Result};

/// Checks that `rows` and `cols` pair up and are finite: a NaN centre has no cell to
/// pick, and silently dropping it would hide a bug upstream.
pub fn check_cells(rows: &[f64], cols: &[f64]) -> Result<()> {
    if rows.len() != cols.len() {
        return Err(Error::invalid("cols", format!("expected {} values (one per row), got {}", rows.len(), cols.len())));
    }
    if let Some(k) = rows.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid("rows", format!("value {k} is not finite ({})", rows[k])));
    }
    if let Some(k) = cols.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid("cols", format!("value {k} is not finite ({})", cols[k])));
    }
    Ok(())
}
