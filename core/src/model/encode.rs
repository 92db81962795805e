//! Writing model files (the trainers' and `p2m model import`'s side), into a caller's
//! buffer.

use core::fmt;

use super::field::{entry as E, header as H};
use super::*;

/// The values of a tensor to write.
#[derive(Debug, Clone, Copy)]
pub enum TensorData<'a> {
    /// f32 values.
    F32(&'a [f32]),
    /// i8 values.
    I8(&'a [i8]),
    /// i32 values.
    I32(&'a [i32]),
}

impl TensorData<'_> {
    /// Elements.
    pub fn len(&self) -> usize {
        match self {
            TensorData::F32(d) => d.len(),
            TensorData::I8(d) => d.len(),
            TensorData::I32(d) => d.len(),
        }
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn dtype(&self) -> Dtype {
        match self {
            TensorData::F32(_) => Dtype::F32,
            TensorData::I8(_) => Dtype::I8,
            TensorData::I32(_) => Dtype::I32,
        }
    }

    fn bytes(&self) -> usize {
        self.len() * self.dtype().size()
    }

    /// Writes the little-endian bytes into `out` (exactly [`Self::bytes`] long).
    fn write(&self, out: &mut [u8]) {
        match self {
            TensorData::F32(d) => {
                for (o, v) in out.chunks_exact_mut(4).zip(d.iter()) {
                    o.copy_from_slice(&v.to_le_bytes());
                }
            }
            TensorData::I8(d) => {
                for (o, v) in out.iter_mut().zip(d.iter()) {
                    *o = *v as u8;
                }
            }
            TensorData::I32(d) => {
                for (o, v) in out.chunks_exact_mut(4).zip(d.iter()) {
                    o.copy_from_slice(&v.to_le_bytes());
                }
            }
        }
    }
}

impl<'a> From<&'a [f32]> for TensorData<'a> {
    fn from(d: &'a [f32]) -> Self {
        TensorData::F32(d)
    }
}

/// A tensor to write: name, shape (rank 1..=4) and values.
#[derive(Debug, Clone, Copy)]
pub struct TensorOut<'a> {
    /// Name, ASCII, at most [`NAME_LEN`] bytes.
    pub name: &'a str,
    /// Shape.
    pub shape: &'a [u32],
    /// Values (`shape`'s product of them).
    pub data: TensorData<'a>,
}

/// Why [`encode`] could not write a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum EncodeError {
    /// The output buffer is shorter than [`encoded_len`].
    BufferTooSmall {
        /// Bytes needed.
        needed: usize,
    },
    /// Tensor `index` has a bad name, rank, or a data length that is not its shape's.
    BadTensor {
        /// Index in the list.
        index: usize,
    },
    /// More than [`MAX_TENSORS`] tensors, or a file over 4 GiB.
    TooLarge,
}

impl fmt::Display for EncodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EncodeError::BufferTooSmall { needed } => {
                write!(f, "output buffer needs {needed} bytes")
            }
            EncodeError::BadTensor { index } => {
                write!(f, "tensor {index} has a bad name, rank or length")
            }
            EncodeError::TooLarge => f.write_str("too many tensors or too much data"),
        }
    }
}

impl core::error::Error for EncodeError {}

/// Bytes [`encode`] writes for these tensors.
pub fn encoded_len(tensors: &[TensorOut<'_>]) -> usize {
    let mut len = 0;
    for t in tensors {
        len = round_up(len, TENSOR_ALIGN) + t.data.bytes();
    }
    data_offset(tensors.len()) + round_up(len, TENSOR_ALIGN)
}

/// Writes a model file into `out` (no allocation); returns its length.
///
/// # Errors
/// An [`EncodeError`].
pub fn encode(
    kind: ModelKind,
    tensors: &[TensorOut<'_>],
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    if tensors.len() > MAX_TENSORS {
        return Err(EncodeError::TooLarge);
    }
    let total = encoded_len(tensors);
    if total > u32::MAX as usize {
        return Err(EncodeError::TooLarge);
    }
    if out.len() < total {
        return Err(EncodeError::BufferTooSmall { needed: total });
    }
    let out = &mut out[..total];
    out.fill(0);
    let data_off = data_offset(tensors.len());
    let mut at = 0usize;
    for (i, t) in tensors.iter().enumerate() {
        let bad = EncodeError::BadTensor { index: i };
        let count: usize = t.shape.iter().map(|d| *d as usize).product();
        if t.name.is_empty()
            || t.name.len() > NAME_LEN
            || !t.name.bytes().all(|b| b.is_ascii_graphic())
            || !(1..=4).contains(&t.shape.len())
            || count != t.data.len()
        {
            return Err(bad);
        }
        at = round_up(at, TENSOR_ALIGN);
        let e = &mut out[HEADER_LEN + i * ENTRY_LEN..HEADER_LEN + (i + 1) * ENTRY_LEN];
        e[E::NAME][..t.name.len()].copy_from_slice(t.name.as_bytes());
        e[E::DTYPE] = t.data.dtype().code();
        e[E::RANK] = t.shape.len() as u8;
        for d in 0..4 {
            let s = t.shape.get(d).copied().unwrap_or(1);
            put(e, E::shape(d), &s.to_le_bytes());
        }
        put(e, E::OFFSET, &(at as u32).to_le_bytes());
        let o = data_off + at;
        t.data.write(&mut out[o..o + t.data.bytes()]);
        at += t.data.bytes();
    }
    put(out, H::MAGIC, &MAGIC);
    put(out, H::VERSION, &VERSION.to_le_bytes());
    put(out, H::KIND, &kind.code().to_le_bytes());
    put(out, H::N_TENSORS, &(tensors.len() as u32).to_le_bytes());
    put(out, H::TABLE_OFF, &(HEADER_LEN as u32).to_le_bytes());
    put(out, H::DATA_OFF, &(data_off as u32).to_le_bytes());
    put(out, H::DATA_LEN, &((total - data_off) as u32).to_le_bytes());
    let crc = CRC.checksum(&out[HEADER_LEN..]);
    put(out, H::CRC64, &crc.to_le_bytes());
    Ok(total)
}
