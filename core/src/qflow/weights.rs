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
    /// d3 weights.
    pub d3_w: [[[[i8; 3]; 3]; DEC]; OUT],
    /// d3 bias.
    pub d3_b: [i32; OUT],
    /// Pixels per unit of d3's accumulator, per output channel.
    pub out_scale: [f32; OUT],
}

/// `(name, dtype, shape)` of every tensor of a flow model file, in file order. A layer's
/// `.rq` tensor holds its int32 biases, multiplier mantissas and right shifts as rows;
/// `corr.rq` the correlation's mantissa and shift.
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
        ("d3.w", Dtype::I8, [OUT as u32, D, 3, 3]),
        ("d3.b", Dtype::I32, [OUT as u32, 1, 1, 1]),
        ("out.scale", Dtype::F32, [OUT as u32, 1, 1, 1]),
    ]
};

fn fill<T: Copy + 'static>(dst: &mut [T], src: impl Iterator<Item = T>) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = s;
    }
}

fn tensor<'a>(view: &ModelView<'a>, i: usize) -> Result<crate::model::TensorView<'a>, ModelError> {
    let (n, d, s) = QFLOW_TENSORS[i];
    view.typed_tensor(n, d, s)
}

/// A `[3, C]` requantisation tensor: biases, mantissas, shifts; each multiplier checked.
fn requant<const C: usize>(view: &ModelView<'_>, i: usize) -> Result<Requant<C>, ModelError> {
    let t = tensor(view, i)?;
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
        d3_w: [[[[0; 3]; 3]; DEC]; OUT],
        d3_b: [0; OUT],
        out_scale: [0.0; OUT],
    };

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
            tensor(view, 0)?.i8s(),
        );
        self.e1 = requant(view, 1)?;
        fill(
            self.e2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            tensor(view, 2)?.i8s(),
        );
        self.e2 = requant(view, 3)?;
        fill(
            self.e3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            tensor(view, 4)?.i8s(),
        );
        self.e3 = requant(view, 5)?;
        let mut ms = [0i32; 2];
        fill(&mut ms, tensor(view, 6)?.i32s());
        if !valid_multiplier(ms[0], ms[1]) {
            let index = usize::from(valid_multiplier(ms[0], 0));
            return Err(ModelError::OutOfRange { name: "corr.rq", index });
        }
        self.corr_m0 = ms[0];
        self.corr_shift = ms[1] as u8;
        // d1's rows are [correlation channels, feature channels].
        let mut vals = tensor(view, 7)?.i8s();
        for co in 0..DEC {
            fill(&mut self.d1_wc[co], vals.by_ref().take(CORR));
            fill(&mut self.d1_wf[co], vals.by_ref().take(ENC));
        }
        self.d1 = requant(view, 8)?;
        fill(
            self.d2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            tensor(view, 9)?.i8s(),
        );
        self.d2 = requant(view, 10)?;
        fill(
            self.d3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            tensor(view, 11)?.i8s(),
        );
        fill(&mut self.d3_b, tensor(view, 12)?.i32s());
        if let Some(i) = self.d3_b.iter().position(|b| !(-BIAS_MAX..=BIAS_MAX).contains(b)) {
            return Err(ModelError::OutOfRange { name: "d3.b", index: i });
        }
        let mut scale = [0f32; OUT];
        fill(&mut scale, tensor(view, 13)?.f32s());
        if let Some(i) = scale.iter().position(|x| !(x.is_finite() && *x > 0.0 && *x < 1.0)) {
            return Err(ModelError::OutOfRange { name: "out.scale", index: i });
        }
        self.out_scale = scale;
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
    /// Bytes [`QFlowWeights::encode`] writes.
    pub const FILE_LEN: usize = {
        let mut len: usize = 0;
        let mut i = 0;
        while i < QFLOW_TENSORS.len() {
            let (_, d, s) = QFLOW_TENSORS[i];
            let n = (s[0] * s[1] * s[2] * s[3]) as usize * d.size();
            len = len.div_ceil(crate::model::TENSOR_ALIGN) * crate::model::TENSOR_ALIGN + n;
            i += 1;
        }
        let table = crate::model::HEADER_LEN + QFLOW_TENSORS.len() * crate::model::ENTRY_LEN;
        table.div_ceil(crate::model::DATA_ALIGN) * crate::model::DATA_ALIGN
            + len.div_ceil(crate::model::TENSOR_ALIGN) * crate::model::TENSOR_ALIGN
    };

    /// Writes the weights as a flow model file into `out` (at least
    /// [`QFlowWeights::FILE_LEN`] bytes); returns its length.
    ///
    /// # Errors
    /// The buffer is too small.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, crate::model::EncodeError> {
        use crate::model::{TensorData as D, TensorOut};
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
            D::I8(self.d3_w.as_flattened().as_flattened().as_flattened()),
            D::I32(&self.d3_b),
            D::F32(&self.out_scale),
        ];
        let list: [TensorOut<'_>; 14] = core::array::from_fn(|i| TensorOut {
            name: QFLOW_TENSORS[i].0,
            shape: &QFLOW_TENSORS[i].2,
            data: data[i],
        });
        crate::model::encode(ModelKind::Flow, &list, out)
    }
}
