//! `.npy` output through the `npyz` crate.

use std::io::BufWriter;
use std::path::Path;

use npyz::WriterBuilder;

/// Writes a little-endian f32 array of the given shape.
pub fn write_f32(path: &Path, shape: &[u64], data: &[f32]) -> Result<(), String> {
    write(path, shape, data)
}

/// Writes a little-endian array of any plain numeric type (f32, u32, i64, ...).
pub fn write<T: npyz::AutoSerialize + Copy>(
    path: &Path,
    shape: &[u64],
    data: &[T],
) -> Result<(), String> {
    let n: u64 = shape.iter().product();
    if n as usize != data.len() {
        return Err(format!("{}: {} values for shape {shape:?}", path.display(), data.len()));
    }
    let f = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut w = BufWriter::new(f);
    let mut writer = npyz::WriteOptions::<T>::new()
        .default_dtype()
        .shape(shape)
        .writer(&mut w)
        .begin_nd()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    writer.extend(data.iter().copied()).map_err(|e| format!("{}: {e}", path.display()))?;
    writer.finish().map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(())
}
