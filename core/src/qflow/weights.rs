//! The network's parameters: the model file's tensors, checked once when loaded, and the
//! reference forward pass over them.

use super::*;

/// The network's parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct QFlowWeights {
    /// e1 weights `[out][in][k_az][k_el]`.
    pub e1_w: [[[[i8; 3]; 3]; STACK]; ENC],
    /// e1 requantisation.
    pub e1: Requant<ENC>,
    /// e2 weights.
    pub e2_w: [[[[i8; 3]; 3]; ENC]; ENC],
    /// e2 requantisation.
    pub e2: Requant<ENC>,
    /// e3 weights.
    pub e3_w: [[[[i8; 3]; 3]; ENC]; ENC],
    /// e3 requantisation.
    pub e3: Requant<ENC>,
    /// Correlation multiplier mantissa.
    pub corr_m0: i32,
    /// Correlation right shift.
    pub corr_shift: u8,
    /// d1 weights on the correlation channels.
    pub d1_wc: [[i8; CORR]; DEC],
    /// d1 weights on the features.
    pub d1_wf: [[i8; ENC]; DEC],
    /// d1 requantisation.
    pub d1: Requant<DEC>,
    /// d2 weights.
    pub d2_w: [[[[i8; 3]; 3]; DEC]; DEC],
    /// d2 requantisation.
    pub d2: Requant<DEC>,
    /// d3 weights; the slots past [`QFlowWeights::outputs`] are zero.
    pub d3_w: [[[[i8; 3]; 3]; DEC]; OUT_SLOTS],
    /// d3 bias.
    pub d3_b: [i32; OUT_SLOTS],
    /// Output units per unit of d3's accumulator, per output channel (pixels for the flow,
    /// metres for the range change).
    pub out_scale: [f32; OUT_SLOTS],
    /// Whether d3 has the range-change output ([`OUT_RANGE`] outputs, else [`OUT_FLOW`]), as
    /// the model file's d3 tensors declare.
    pub range_flow: bool,
}

/// `(name, dtype, shape)` of every tensor of a flow model file, in file order. A layer's
/// `.rq` tensor holds its int32 biases, multiplier mantissas and right shifts as rows;
/// `corr.rq` the correlation's mantissa and shift. The d3 tensors' first dimension, given
/// here as the paper's [`OUT_FLOW`], is the model's outputs: [`OUT_FLOW`] or [`OUT_RANGE`]
/// ([`QFlowWeights::tensor_shape`]).
pub const QFLOW_TENSORS: [(&str, Dtype, [u32; 4]); 14] = {
    const E: u32 = ENC as u32;
    const D: u32 = DEC as u32;
    [
        ("e1.w", Dtype::I8, [E, STACK as u32, 3, 3]),
        ("e1.rq", Dtype::I32, [3, E, 1, 1]),
        ("e2.w", Dtype::I8, [E, E, 3, 3]),
        ("e2.rq", Dtype::I32, [3, E, 1, 1]),
        ("e3.w", Dtype::I8, [E, E, 3, 3]),
        ("e3.rq", Dtype::I32, [3, E, 1, 1]),
        ("corr.rq", Dtype::I32, [2, 1, 1, 1]),
        ("d1.w", Dtype::I8, [D, (CORR + ENC) as u32, 1, 1]),
        ("d1.rq", Dtype::I32, [3, D, 1, 1]),
        ("d2.w", Dtype::I8, [D, D, 3, 3]),
        ("d2.rq", Dtype::I32, [3, D, 1, 1]),
        ("d3.w", Dtype::I8, [OUT_FLOW as u32, D, 3, 3]),
        ("d3.b", Dtype::I32, [OUT_FLOW as u32, 1, 1, 1]),
        ("out.scale", Dtype::F32, [OUT_FLOW as u32, 1, 1, 1]),
    ]
};

/// Bytes of a flow model file whose d3 has `outputs` outputs.
const fn file_len(outputs: usize) -> usize {
    let mut len: usize = 0;
    let mut i = 0;
    while i < QFLOW_TENSORS.len() {
        let d = QFLOW_TENSORS[i].1;
        let s = shape_for(i, outputs);
        let n = (s[0] * s[1] * s[2] * s[3]) as usize * d.size();
        len = len.div_ceil(crate::model::TENSOR_ALIGN) * crate::model::TENSOR_ALIGN + n;
        i += 1;
    }
    let table = crate::model::HEADER_LEN + QFLOW_TENSORS.len() * crate::model::ENTRY_LEN;
    table.div_ceil(crate::model::DATA_ALIGN) * crate::model::DATA_ALIGN
        + len.div_ceil(crate::model::TENSOR_ALIGN) * crate::model::TENSOR_ALIGN
}

fn fill<T: Copy + 'static>(dst: &mut [T], src: impl Iterator<Item = T>) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = s;
    }
}

/// The first of the d3 tensors in [`QFLOW_TENSORS`].
const D3_FIRST: usize = 11;

/// Tensor `i` of [`QFLOW_TENSORS`] with the shape a model of `outputs` outputs has.
const fn shape_for(i: usize, outputs: usize) -> [u32; 4] {
    let mut s = QFLOW_TENSORS[i].2;
    if i >= D3_FIRST {
        s[0] = outputs as u32;
    }
    s
}

fn tensor<'a>(
    view: &ModelView<'a>,
    i: usize,
    outputs: usize,
) -> Result<crate::model::TensorView<'a>, ModelError> {
    let (n, d, _) = QFLOW_TENSORS[i];
    view.typed_tensor(n, d, shape_for(i, outputs))
}

/// A `[3, C]` requantisation tensor: biases, mantissas, shifts; each multiplier checked.
fn requant<const C: usize>(view: &ModelView<'_>, i: usize) -> Result<Requant<C>, ModelError> {
    let t = tensor(view, i, OUT_FLOW)?;
    let mut v = [[0i32; C]; 3];
    fill(v.as_flattened_mut(), t.i32s());
    let mut rq = Requant::<C>::ZERO;
    for c in 0..C {
        if !(-BIAS_MAX..=BIAS_MAX).contains(&v[0][c]) {
            return Err(ModelError::OutOfRange { name: QFLOW_TENSORS[i].0, index: c });
        }
        let (m0, sh) = (v[1][c], v[2][c]);
        if !valid_multiplier(m0, sh) {
            let index = if valid_multiplier(m0, 0) { 2 * C + c } else { C + c };
            return Err(ModelError::OutOfRange { name: QFLOW_TENSORS[i].0, index });
        }
        rq.bias[c] = v[0][c];
        rq.m0[c] = m0;
        rq.shift[c] = sh as u8;
    }
    Ok(rq)
}

impl QFlowWeights {
    /// All zero.
    pub const ZERO: QFlowWeights = QFlowWeights {
        e1_w: [[[[0; 3]; 3]; STACK]; ENC],
        e1: Requant::ZERO,
        e2_w: [[[[0; 3]; 3]; ENC]; ENC],
        e2: Requant::ZERO,
        e3_w: [[[[0; 3]; 3]; ENC]; ENC],
        e3: Requant::ZERO,
        corr_m0: 0,
        corr_shift: 0,
        d1_wc: [[0; CORR]; DEC],
        d1_wf: [[0; ENC]; DEC],
        d1: Requant::ZERO,
        d2_w: [[[[0; 3]; 3]; DEC]; DEC],
        d2: Requant::ZERO,
        d3_w: [[[[0; 3]; 3]; DEC]; OUT_SLOTS],
        d3_b: [0; OUT_SLOTS],
        out_scale: [0.0; OUT_SLOTS],
        range_flow: false,
    };

    /// d3's outputs: [`OUT_RANGE`] for a range-flow model, else [`OUT_FLOW`].
    pub const fn outputs(&self) -> usize {
        if self.range_flow {
            OUT_RANGE
        } else {
            OUT_FLOW
        }
    }

    /// The shape tensor `i` of [`QFLOW_TENSORS`] has in this model's file.
    pub const fn tensor_shape(&self, i: usize) -> [u32; 4] {
        shape_for(i, self.outputs())
    }

    /// Loads a flow model file, checking every name, type, shape and range.
    ///
    /// # Errors
    /// The first problem, typed.
    pub fn load(&mut self, view: &ModelView<'_>) -> Result<(), ModelError> {
        if view.kind() != ModelKind::Flow.code() {
            return Err(ModelError::WrongKind {
                expected: ModelKind::Flow.code(),
                got: view.kind(),
            });
        }
        fill(
            self.e1_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            tensor(view, 0, OUT_FLOW)?.i8s(),
        );
        self.e1 = requant(view, 1)?;
        fill(
            self.e2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            tensor(view, 2, OUT_FLOW)?.i8s(),
        );
        self.e2 = requant(view, 3)?;
        fill(
            self.e3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            tensor(view, 4, OUT_FLOW)?.i8s(),
        );
        self.e3 = requant(view, 5)?;
        let mut ms = [0i32; 2];
        fill(&mut ms, tensor(view, 6, OUT_FLOW)?.i32s());
        if !valid_multiplier(ms[0], ms[1]) {
            let index = usize::from(valid_multiplier(ms[0], 0));
            return Err(ModelError::OutOfRange { name: "corr.rq", index });
        }
        self.corr_m0 = ms[0];
        self.corr_shift = ms[1] as u8;
        // d1's rows are [correlation channels, feature channels].
        let mut vals = tensor(view, 7, OUT_FLOW)?.i8s();
        for co in 0..DEC {
            fill(&mut self.d1_wc[co], vals.by_ref().take(CORR));
            fill(&mut self.d1_wf[co], vals.by_ref().take(ENC));
        }
        self.d1 = requant(view, 8)?;
        fill(
            self.d2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            tensor(view, 9, OUT_FLOW)?.i8s(),
        );
        self.d2 = requant(view, 10)?;
        // d3's outputs are what its weights declare; a shape that is neither is reported
        // against the paper's.
        let range = view.find("d3.w").is_some_and(|t| t.shape[0] == OUT_RANGE as u32);
        let outputs = if range { OUT_RANGE } else { OUT_FLOW };
        self.d3_w = [[[[0; 3]; 3]; DEC]; OUT_SLOTS];
        self.d3_b = [0; OUT_SLOTS];
        fill(
            self.d3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            tensor(view, 11, outputs)?.i8s(),
        );
        fill(&mut self.d3_b, tensor(view, 12, outputs)?.i32s());
        if let Some(i) = self.d3_b.iter().position(|b| !(-BIAS_MAX..=BIAS_MAX).contains(b)) {
            return Err(ModelError::OutOfRange { name: "d3.b", index: i });
        }
        let mut scale = [0f32; OUT_SLOTS];
        fill(&mut scale, tensor(view, 13, outputs)?.f32s());
        if let Some(i) =
            scale[..outputs].iter().position(|x| !(x.is_finite() && *x > 0.0 && *x < 1.0))
        {
            return Err(ModelError::OutOfRange { name: "out.scale", index: i });
        }
        self.out_scale = scale;
        self.range_flow = range;
        Ok(())
    }
}

impl QFlowWeights {
    /// The requantisations as the fast kernels apply them: e1, e2, e3, d1 and d2 (d1 and d2
    /// have DEC channels, the encoder's layers the first ENC), and the correlation's.
    pub(crate) fn scales(&self) -> ([[Scale; DEC]; 5], Scale) {
        fn layer<const C: usize>(rq: &Requant<C>) -> [Scale; DEC] {
            core::array::from_fn(|c| {
                Scale::new(
                    rq.m0.get(c).copied().unwrap_or(0),
                    rq.shift.get(c).copied().unwrap_or(0),
                )
            })
        }
        let l =
            [layer(&self.e1), layer(&self.e2), layer(&self.e3), layer(&self.d1), layer(&self.d2)];
        (l, Scale::new(self.corr_m0, self.corr_shift))
    }
}

impl QFlowWeights {
    /// Bytes [`QFlowWeights::encode`] writes for a range-flow model (a paper-form model's
    /// file is shorter; [`QFlowWeights::file_len`]).
    pub const FILE_LEN: usize = file_len(OUT_RANGE);

    /// Bytes [`QFlowWeights::encode`] writes for this model.
    pub const fn file_len(&self) -> usize {
        file_len(self.outputs())
    }

    /// Writes the weights as a flow model file into `out` (at least
    /// [`QFlowWeights::FILE_LEN`] bytes); returns its length.
    ///
    /// # Errors
    /// The buffer is too small.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, crate::model::EncodeError> {
        self.encode_with(self.outputs(), out)
    }

    /// [`QFlowWeights::encode`] with `n` (at most [`OUT_SLOTS`]) d3 outputs in the file.
    pub(crate) fn encode_with(
        &self,
        n: usize,
        out: &mut [u8],
    ) -> Result<usize, crate::model::EncodeError> {
        use crate::model::{TensorData as D, TensorOut};
        let n = n.min(OUT_SLOTS);
        fn rq<const C: usize>(r: &Requant<C>) -> [[i32; C]; 3] {
            [r.bias, r.m0, r.shift.map(i32::from)]
        }
        let (e1, e2, e3, d1, d2) =
            (rq(&self.e1), rq(&self.e2), rq(&self.e3), rq(&self.d1), rq(&self.d2));
        let corr = [self.corr_m0, i32::from(self.corr_shift)];
        let mut d1w = [[0i8; CORR + ENC]; DEC];
        for co in 0..DEC {
            d1w[co][..CORR].copy_from_slice(&self.d1_wc[co]);
            d1w[co][CORR..].copy_from_slice(&self.d1_wf[co]);
        }
        let data: [D<'_>; 14] = [
            D::I8(self.e1_w.as_flattened().as_flattened().as_flattened()),
            D::I32(e1.as_flattened()),
            D::I8(self.e2_w.as_flattened().as_flattened().as_flattened()),
            D::I32(e2.as_flattened()),
            D::I8(self.e3_w.as_flattened().as_flattened().as_flattened()),
            D::I32(e3.as_flattened()),
            D::I32(&corr),
            D::I8(d1w.as_flattened()),
            D::I32(d1.as_flattened()),
            D::I8(self.d2_w.as_flattened().as_flattened().as_flattened()),
            D::I32(d2.as_flattened()),
            D::I8(self.d3_w[..n].as_flattened().as_flattened().as_flattened()),
            D::I32(&self.d3_b[..n]),
            D::F32(&self.out_scale[..n]),
        ];
        let shapes: [[u32; 4]; 14] = core::array::from_fn(|i| shape_for(i, n));
        let list: [TensorOut<'_>; 14] = core::array::from_fn(|i| TensorOut {
            name: QFLOW_TENSORS[i].0,
            shape: &shapes[i],
            data: data[i],
        });
        crate::model::encode(ModelKind::Flow, &list, out)
    }
}
