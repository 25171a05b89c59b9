//! ESRI ASCII grid export of terrain and canopy rasters.
use std::io::Write;
use std::path::Path;

use crate::error::Result;
use crate::pipeline::raster::Raster;

/// Writes `r` with its lower-left corner in world coordinates (`origin` + raster offset);
/// `z_shift` is added to every value (the origin height for DTM/DSM, 0 for a CHM).
pub fn write_ascii_grid(path: &Path, r: &Raster, origin: [f64; 3], z_shift: f64) -> Result<()> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(w, "ncols {}", r.nx)?;
    writeln!(w, "nrows {}", r.ny)?;
    writeln!(w, "xllcorner {:.4}", origin[0] + r.x0 as f64)?;
    writeln!(w, "yllcorner {:.4}", origin[1] + r.y0 as f64)?;
    writeln!(w, "cellsize {}", r.cell)?;
    writeln!(w, "NODATA_value -9999")?;
    // Rows run north to south in the format; the raster stores south first.
    for j in (0..r.ny).rev() {
        let row: Vec<String> = (0..r.nx)
            .map(|i| {
                let v = r.get(i, j);
                if v.is_finite() { format!("{:.3}", v as f64 + z_shift) } else { "-9999".into() }
            })
            .collect();
        writeln!(w, "{}", row.join(" "))?;
    }
    w.flush()?;
    Ok(())
}
