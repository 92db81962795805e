//! The core's model file: a small header, a tensor table and aligned little-endian data,
//! read in place from a `&[u8]` (a file in the shell, `include_bytes!` or flash on firmware).
//!
//! # Layout (version 1, all integers little-endian)
//!
//! ```text
//! header, 64 bytes
//!    0  magic       b"P2MMODEL"
//!    8  version     u16 = 1
//!   10  kind        u16 (1 = policy, 2 = int8 point-flow network)
//!   12  n_tensors   u32 (<= MAX_TENSORS)
//!   16  table_off   u32 = 64
//!   20  data_off    u32 (64-aligned, = 64 + 64 n_tensors rounded up)
//!   24  data_len    u32
//!   28  reserved    u32 = 0
//!   32  crc64       u64: CRC-64/XZ of every byte from 64 to the end
//!   40  reserved    24 bytes = 0
//! tensor table, 64 bytes per tensor
//!    0  name        40 bytes, ASCII, NUL-padded
//!   40  dtype       u8 (1 = f32, 2 = i8, 3 = i32)
//!   41  rank        u8 (1..=4)
//!   42  reserved    u16 = 0
//!   44  shape       4 x u32 (unused dimensions 1)
//!   60  offset      u32 into the data, 16-aligned
//! data
//! ```
//!
//! [`ModelView::parse`] checks the header, the table and the checksum once and returns a
//! typed [`ModelError`] naming the first problem; loading a network then checks every name
//! and shape it needs and that every value is finite. After that nothing can fail.

use core::fmt;

/// File magic.
pub const MAGIC: [u8; 8] = *b"P2MMODEL";
/// The format version this core reads and writes.
pub const VERSION: u16 = 1;
/// Header length.
pub const HEADER_LEN: usize = field::header::RESERVED1.end;
/// Tensor table entry length.
pub const ENTRY_LEN: usize = field::entry::OFFSET.end;
/// Longest tensor name.
pub const NAME_LEN: usize = field::entry::NAME.end;
/// Most tensors in one file.
pub const MAX_TENSORS: usize = 64;
/// Alignment of the data section.
pub const DATA_ALIGN: usize = 64;
/// Alignment of each tensor inside the data.
pub const TENSOR_ALIGN: usize = 16;
/// The tensor in which a policy file may name the flow stage it was trained behind
/// ([`ModelView::flow_stage`]): i8, rank 1, the name's ASCII bytes.
pub const FLOW_STAGE_TENSOR: &str = "flow_stage";
/// Longest flow-stage name a file may carry, bytes (with a NUL, it fits the C ABI's
/// `P2M_MAX_FLOW_NAME`).
pub const FLOW_STAGE_MAX: usize = 31;

const CRC: crc::Crc<u64> = crc::Crc::<u64>::new(&crc::CRC_64_XZ);

/// What a model file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ModelKind {
    /// The P2M policy network (f32).
    Policy,
    /// The int8 point-flow network.
    Flow,
}

impl ModelKind {
    /// The header code.
    pub const fn code(self) -> u16 {
        match self {
            ModelKind::Policy => 1,
            ModelKind::Flow => 2,
        }
    }
}

/// Element type of a tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Dtype {
    /// IEEE-754 binary32, little-endian.
    F32,
    /// Signed 8-bit integer.
    I8,
    /// Signed 32-bit integer, little-endian.
    I32,
}

impl Dtype {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::I8 => 1,
        }
    }
    const fn code(self) -> u8 {
        match self {
            Dtype::F32 => 1,
            Dtype::I8 => 2,
            Dtype::I32 => 3,
        }
    }
    const fn from_code(c: u8) -> Option<Dtype> {
        match c {
            1 => Some(Dtype::F32),
            2 => Some(Dtype::I8),
            3 => Some(Dtype::I32),
            _ => None,
        }
    }
}

/// Why a model file was refused. The first problem found is reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ModelError {
    /// The file ends before `needed` bytes.
    Truncated {
        /// Bytes the header or table says the file has.
        needed: usize,
        /// Bytes present.
        got: usize,
    },
    /// Not a p2m model file.
    BadMagic,
    /// A format version this core does not read.
    UnsupportedVersion {
        /// The file's version.
        got: u16,
    },
    /// The file holds another kind of model.
    WrongKind {
        /// The kind asked for.
        expected: u16,
        /// The file's kind.
        got: u16,
    },
    /// The header's layout fields are inconsistent (which field).
    BadHeader(&'static str),
    /// More than [`MAX_TENSORS`] tensors.
    TooManyTensors {
        /// The count in the header.
        got: u32,
    },
    /// The checksum does not match: the file is damaged.
    ChecksumMismatch {
        /// Stored in the header.
        stored: u64,
        /// Computed over the file.
        computed: u64,
    },
    /// Table entry `index` is malformed (which field).
    BadEntry {
        /// Table index.
        index: usize,
        /// The field.
        field: &'static str,
    },
    /// A tensor the network needs is absent.
    MissingTensor(&'static str),
    /// A tensor has the wrong shape.
    WrongShape {
        /// Its name.
        name: &'static str,
        /// The shape the network needs.
        expected: [u32; 4],
        /// The file's.
        got: [u32; 4],
    },
    /// A tensor has the wrong element type.
    WrongDtype(&'static str),
    /// A value is NaN or infinite.
    NonFinite {
        /// The tensor.
        name: &'static str,
        /// Element index.
        index: usize,
    },
    /// An integer parameter (a requantisation multiplier or shift, a scale) is outside
    /// the range the kernels accept.
    OutOfRange {
        /// The tensor.
        name: &'static str,
        /// Element index.
        index: usize,
    },
    /// A tensor that holds a name ([`FLOW_STAGE_TENSOR`]) is not one: a byte that is not
    /// printable ASCII (its index), or more than [`FLOW_STAGE_MAX`] bytes or none (the
    /// length).
    BadName {
        /// The tensor.
        name: &'static str,
        /// The byte's index, or the length.
        index: usize,
    },
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelError::Truncated { needed, got } => {
                write!(f, "truncated: {needed} bytes needed, {got} present")
            }
            ModelError::BadMagic => f.write_str("not a p2m model file (bad magic)"),
            ModelError::UnsupportedVersion { got } => {
                write!(f, "format version {got} is not supported (this build reads {VERSION})")
            }
            ModelError::WrongKind { expected, got } => {
                write!(f, "model kind {got}, expected {expected}")
            }
            ModelError::BadHeader(field) => write!(f, "header field {field} is inconsistent"),
            ModelError::TooManyTensors { got } => {
                write!(f, "{got} tensors (at most {MAX_TENSORS})")
            }
            ModelError::ChecksumMismatch { stored, computed } => write!(
                f,
                "checksum mismatch (stored {stored:016x}, computed {computed:016x}): the file is damaged"
            ),
            ModelError::BadEntry { index, field } => {
                write!(f, "tensor table entry {index}: bad {field}")
            }
            ModelError::MissingTensor(n) => write!(f, "tensor '{n}' is missing"),
            ModelError::WrongShape { name, expected, got } => {
                write!(f, "tensor '{name}' has shape {got:?}, expected {expected:?}")
            }
            ModelError::WrongDtype(n) => write!(f, "tensor '{n}' has the wrong element type"),
            ModelError::NonFinite { name, index } => {
                write!(f, "tensor '{name}' element {index} is not finite")
            }
            ModelError::OutOfRange { name, index } => {
                write!(f, "tensor '{name}' element {index} is out of the kernels' range")
            }
            ModelError::BadName { name, index } => write!(
                f,
                "tensor '{name}' is not a name of 1 to {FLOW_STAGE_MAX} printable ASCII bytes \
                 (byte {index}, or its length)"
            ),
        }
    }
}

impl core::error::Error for ModelError {}

/// Byte positions of the header's and a table entry's fields (the layout in the module
/// docs); the parser and [`encode`] both read them from here.
mod field {
    /// A multi-byte field: its byte range.
    pub type Field = core::ops::Range<usize>;

    /// The header.
    pub mod header {
        use super::Field;
        /// `b"P2MMODEL"`.
        pub const MAGIC: Field = 0..8;
        /// u16.
        pub const VERSION: Field = 8..10;
        /// u16.
        pub const KIND: Field = 10..12;
        /// u32.
        pub const N_TENSORS: Field = 12..16;
        /// u32.
        pub const TABLE_OFF: Field = 16..20;
        /// u32.
        pub const DATA_OFF: Field = 20..24;
        /// u32.
        pub const DATA_LEN: Field = 24..28;
        /// u32, zero.
        pub const RESERVED0: Field = 28..32;
        /// u64.
        pub const CRC64: Field = 32..40;
        /// Zero.
        pub const RESERVED1: Field = 40..64;
    }

    /// A tensor table entry.
    pub mod entry {
        use super::Field;
        /// ASCII, NUL-padded.
        pub const NAME: Field = 0..40;
        /// u8.
        pub const DTYPE: usize = 40;
        /// u8.
        pub const RANK: usize = 41;
        /// u16, zero.
        pub const RESERVED: Field = 42..44;
        /// Dimension `d` (0..4), u32.
        pub const fn shape(d: usize) -> Field {
            44 + 4 * d..48 + 4 * d
        }
        /// u32, into the data.
        pub const OFFSET: Field = 60..64;
    }
}

use field::{entry as E, header as H, Field};

mod encode;

pub use encode::{encode, encoded_len, EncodeError, TensorData, TensorOut};

/// The [`FLOW_STAGE_TENSOR`] entry declaring `name` (`len` holding `name.len()`), or `None`
/// where `name` is not 1 to [`FLOW_STAGE_MAX`] printable ASCII bytes: what a writer appends
/// for [`ModelView::flow_stage`] to read.
pub fn flow_stage_tensor<'a>(name: &'a str, len: &'a [u32; 1]) -> Option<TensorOut<'a>> {
    let fits = (1..=FLOW_STAGE_MAX).contains(&name.len()) && len[0] as usize == name.len();
    (fits && name.bytes().all(|b| b.is_ascii_graphic())).then(|| TensorOut {
        name: FLOW_STAGE_TENSOR,
        shape: len,
        // Printable ASCII bytes are below 128: as i8 they are the same bytes.
        data: TensorData::I8(bytemuck::cast_slice(name.as_bytes())),
    })
}

fn u16_at(b: &[u8], f: Field) -> u16 {
    u16::from_le_bytes([b[f.start], b[f.start + 1]])
}
fn u32_at(b: &[u8], f: Field) -> u32 {
    u32::from_le_bytes([b[f.start], b[f.start + 1], b[f.start + 2], b[f.start + 3]])
}
fn u64_at(b: &[u8], f: Field) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[f.start..f.start + 8]);
    u64::from_le_bytes(a)
}
fn put(b: &mut [u8], f: Field, v: &[u8]) {
    b[f].copy_from_slice(v);
}

/// One tensor of a checked file: its name, type, shape and bytes.
#[derive(Debug, Clone, Copy)]
pub struct TensorView<'a> {
    name: &'a [u8],
    /// Element type.
    pub dtype: Dtype,
    /// Shape, unused dimensions 1.
    pub shape: [u32; 4],
    /// Rank.
    pub rank: u8,
    data: &'a [u8],
}

impl<'a> TensorView<'a> {
    /// The name (ASCII).
    pub fn name(&self) -> &'a str {
        core::str::from_utf8(self.name).unwrap_or("")
    }

    /// Elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size()
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The f32 values, decoded from little-endian in place.
    pub fn f32s(&self) -> impl Iterator<Item = f32> + 'a {
        self.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
    }

    /// The i8 values.
    pub fn i8s(&self) -> impl Iterator<Item = i8> + 'a {
        self.data.iter().map(|&b| b as i8)
    }

    /// The i32 values, decoded from little-endian in place.
    pub fn i32s(&self) -> impl Iterator<Item = i32> + 'a {
        self.data.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
    }
}

/// A checked model file, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct ModelView<'a> {
    bytes: &'a [u8],
    kind: u16,
    n: usize,
    data_off: usize,
}

impl<'a> ModelView<'a> {
    /// Checks the header, the tensor table and the checksum.
    ///
    /// # Errors
    /// The first problem, as a [`ModelError`].
    pub fn parse(bytes: &'a [u8]) -> Result<Self, ModelError> {
        if bytes.len() < HEADER_LEN {
            return Err(ModelError::Truncated { needed: HEADER_LEN, got: bytes.len() });
        }
        if bytes[H::MAGIC] != MAGIC {
            return Err(ModelError::BadMagic);
        }
        let version = u16_at(bytes, H::VERSION);
        if version != VERSION {
            return Err(ModelError::UnsupportedVersion { got: version });
        }
        let kind = u16_at(bytes, H::KIND);
        let n = u32_at(bytes, H::N_TENSORS);
        if n as usize > MAX_TENSORS {
            return Err(ModelError::TooManyTensors { got: n });
        }
        let n = n as usize;
        if u32_at(bytes, H::TABLE_OFF) as usize != HEADER_LEN {
            return Err(ModelError::BadHeader("table_off"));
        }
        let data_off = u32_at(bytes, H::DATA_OFF) as usize;
        if data_off != data_offset(n) {
            return Err(ModelError::BadHeader("data_off"));
        }
        let data_len = u32_at(bytes, H::DATA_LEN) as usize;
        if u32_at(bytes, H::RESERVED0) != 0 || bytes[H::RESERVED1].iter().any(|b| *b != 0) {
            return Err(ModelError::BadHeader("reserved"));
        }
        let needed = data_off + data_len;
        if bytes.len() < needed {
            return Err(ModelError::Truncated { needed, got: bytes.len() });
        }
        if bytes.len() > needed {
            return Err(ModelError::BadHeader("data_len"));
        }
        let stored = u64_at(bytes, H::CRC64);
        let computed = CRC.checksum(&bytes[HEADER_LEN..]);
        // Under the fuzzer the checksum is not checked, so mutations reach the table checks.
        if stored != computed && !cfg!(fuzzing) {
            return Err(ModelError::ChecksumMismatch { stored, computed });
        }
        let view = ModelView { bytes, kind, n, data_off };
        for i in 0..n {
            view.entry(i)?;
        }
        Ok(view)
    }

    /// The model kind code.
    pub fn kind(&self) -> u16 {
        self.kind
    }

    /// Tensors in the file.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the file holds no tensors.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Table entry `i`, checked.
    ///
    /// # Errors
    /// [`ModelError::BadEntry`] naming the field.
    pub fn entry(&self, i: usize) -> Result<TensorView<'a>, ModelError> {
        let bad = |field| ModelError::BadEntry { index: i, field };
        if i >= self.n {
            return Err(bad("index"));
        }
        let e = &self.bytes[HEADER_LEN + i * ENTRY_LEN..HEADER_LEN + (i + 1) * ENTRY_LEN];
        let field = &e[E::NAME];
        let name_len = field.iter().position(|b| *b == 0).unwrap_or(NAME_LEN);
        let name = &field[..name_len];
        if name.is_empty()
            || !name.iter().all(|b| b.is_ascii_graphic())
            || field[name_len..].iter().any(|b| *b != 0)
        {
            return Err(bad("name"));
        }
        let dtype = Dtype::from_code(e[E::DTYPE]).ok_or(bad("dtype"))?;
        let rank = e[E::RANK];
        if !(1..=4).contains(&rank) {
            return Err(bad("rank"));
        }
        if u16_at(e, E::RESERVED) != 0 {
            return Err(bad("reserved"));
        }
        let mut shape = [1u32; 4];
        let mut count: usize = 1;
        for (d, s) in shape.iter_mut().enumerate() {
            *s = u32_at(e, E::shape(d));
            if (d as u8) >= rank && *s != 1 {
                return Err(bad("shape"));
            }
            count = count.checked_mul(*s as usize).ok_or(bad("shape"))?;
        }
        let offset = u32_at(e, E::OFFSET) as usize;
        if !offset.is_multiple_of(TENSOR_ALIGN) {
            return Err(bad("offset alignment"));
        }
        let data = &self.bytes[self.data_off..];
        let len = count.checked_mul(dtype.size()).ok_or(bad("shape"))?;
        let end = offset.checked_add(len).ok_or(bad("offset"))?;
        if end > data.len() {
            return Err(bad("offset"));
        }
        Ok(TensorView { name, dtype, shape, rank, data: &data[offset..end] })
    }

    /// The tensor named `name`.
    pub fn find(&self, name: &str) -> Option<TensorView<'a>> {
        (0..self.n).filter_map(|i| self.entry(i).ok()).find(|t| t.name == name.as_bytes())
    }

    /// The tensor `name` as f32 with exactly `shape`, every value finite.
    ///
    /// # Errors
    /// Missing, wrong type, wrong shape or non-finite.
    pub fn f32_tensor(
        &self,
        name: &'static str,
        shape: [u32; 4],
    ) -> Result<TensorView<'a>, ModelError> {
        let t = self.find(name).ok_or(ModelError::MissingTensor(name))?;
        if t.dtype != Dtype::F32 {
            return Err(ModelError::WrongDtype(name));
        }
        if t.shape != shape {
            return Err(ModelError::WrongShape { name, expected: shape, got: t.shape });
        }
        if let Some(index) = t.f32s().position(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite { name, index });
        }
        Ok(t)
    }

    /// The flow stage the file says its policy was trained behind, as `p2m bench --flow`
    /// and `models.flow` name one (`association-rigid-7`, `none`, `block`, or `network`
    /// for an int8 flow network file); `None` where the file names none (files written by
    /// earlier builds, and ONNX imports without `--flow-stage`).
    ///
    /// # Errors
    /// [`ModelError::WrongDtype`] or [`ModelError::WrongShape`] for a [`FLOW_STAGE_TENSOR`]
    /// that is not i8 of rank 1, [`ModelError::BadName`] for one that is not a name.
    pub fn flow_stage(&self) -> Result<Option<&'a str>, ModelError> {
        let name = FLOW_STAGE_TENSOR;
        let Some(t) = self.find(name) else { return Ok(None) };
        if t.dtype != Dtype::I8 {
            return Err(ModelError::WrongDtype(name));
        }
        if t.rank != 1 {
            let expected = [t.len() as u32, 1, 1, 1];
            return Err(ModelError::WrongShape { name, expected, got: t.shape });
        }
        if t.data.is_empty() || t.data.len() > FLOW_STAGE_MAX {
            return Err(ModelError::BadName { name, index: t.data.len() });
        }
        if let Some(index) = t.data.iter().position(|b| !b.is_ascii_graphic()) {
            return Err(ModelError::BadName { name, index });
        }
        // Printable ASCII is UTF-8: the error cannot happen.
        core::str::from_utf8(t.data).map(Some).map_err(|_| ModelError::BadName { name, index: 0 })
    }

    /// The tensor `name` of type `dtype` with exactly `shape` (any values).
    ///
    /// # Errors
    /// Missing, wrong type or wrong shape.
    pub fn typed_tensor(
        &self,
        name: &'static str,
        dtype: Dtype,
        shape: [u32; 4],
    ) -> Result<TensorView<'a>, ModelError> {
        let t = self.find(name).ok_or(ModelError::MissingTensor(name))?;
        if t.dtype != dtype {
            return Err(ModelError::WrongDtype(name));
        }
        if t.shape != shape {
            return Err(ModelError::WrongShape { name, expected: shape, got: t.shape });
        }
        Ok(t)
    }
}

const fn round_up(v: usize, a: usize) -> usize {
    v.div_ceil(a) * a
}

const fn data_offset(n: usize) -> usize {
    round_up(HEADER_LEN + n * ENTRY_LEN, DATA_ALIGN)
}
