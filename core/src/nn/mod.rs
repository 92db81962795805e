//! Reference f32 kernels of the policy network, and the network itself
//! (p2m-reference.md section 6).
//!
//! These are the specification: plain loops in PyTorch's layouts (conv weights
//! `[out][in][kw][kh]` over tensors `[c][w][h]`, linear weights `[out][in]`), summed in a fixed
//! order with no fused multiply-add, so every target produces the same bits. A faster kernel
//! must reproduce them.
//!
//! Approximate functions and their error bounds (tested against f64 in `tests`):
//! - ELU's negative side uses [`expm1_nonpos`], branch-free so it vectorises: relative error
//!   at most [`EXPM1_REL_BOUND`] (worst seen 1.4e-7, near -ln2 / 2) against f64 `e^x - 1`, checked
//!   on every f32 of a dense sweep of [-100, 0], around each switch of its range reduction and in
//!   the tail.
//! - LayerNorm uses `libm::sqrtf`, correctly rounded (IEEE), so exact.

mod fast;
mod math;
mod reference;

use fast::block_weights;
pub use fast::{conv2d_co, conv_weights_t, dense_blocked, dense_t, DENSE_BLOCK};
pub use math::{elu, expm1_nonpos, layer_norm, leaky_relu, EXPM1_REL_BOUND};
pub use reference::{conv2d_ref, dense_ref};

use crate::dims::{MAP_H, MAP_W};
use crate::flow::FlowKind;
use crate::model::{ModelError, ModelKind, ModelView};

/// A shape padded with ones to rank 4.
const fn shape4(s: &[u32]) -> [u32; 4] {
    let mut out = [1u32; 4];
    let mut i = 0;
    while i < s.len() && i < 4 {
        out[i] = s[i];
        i += 1;
    }
    out
}

/// Policy input channels of the paper's layout (distance map, elevation flow, azimuth flow).
pub const OBS_C: usize = 3;
/// Policy input channels of the range-flow layout: the paper's three, then the change of
/// range over the flow pair (`PointFlow` channel 2, m / [`FLOW_SCALE_RANGE_M`]).
///
/// [`FLOW_SCALE_RANGE_M`]: crate::dims::FLOW_SCALE_RANGE_M
pub const OBS_C_RANGE: usize = 4;
/// Channels of [`Lidar`]: the widest layout's. A paper-layout policy reads the first
/// [`OBS_C`] and never the rest.
pub const OBS_C_MAX: usize = OBS_C_RANGE;
/// State values: unit vector to the goal (3), velocity / 5 (3), last action / 10 (3).
pub const STATE_LEN: usize = 9;
/// Action: world-frame acceleration command, m/s^2.
pub const ACTION_LEN: usize = 3;

/// Conv1: 3 (or 4, [`ObsLayout::RangeFlow`]) -> 4, kernel (5, 3), stride (1, 1), pad (2, 1).
pub const C1: usize = 4;
/// Conv2: 4 -> 16, stride (2, 1).
pub const C2: usize = 16;
/// Conv3: 16 -> 16, stride (2, 2).
pub const C3: usize = 16;
/// Kernel width (azimuth).
pub const KW: usize = 5;
/// Kernel height (elevation).
pub const KH: usize = 3;
/// Padding along azimuth.
pub const PW: usize = 2;
/// Padding along elevation.
pub const PH: usize = 1;

/// Output size of a convolution along one axis.
pub const fn conv_out(input: usize, k: usize, stride: usize, pad: usize) -> usize {
    (input + 2 * pad - k) / stride + 1
}

/// Conv1 output width and height.
pub const W1: usize = conv_out(MAP_W, KW, 1, PW);
/// Conv1 output height.
pub const H1: usize = conv_out(MAP_H, KH, 1, PH);
/// Conv2 output width.
pub const W2: usize = conv_out(W1, KW, 2, PW);
/// Conv2 output height.
pub const H2: usize = conv_out(H1, KH, 1, PH);
/// Conv3 output width.
pub const W3: usize = conv_out(W2, KW, 2, PW);
/// Conv3 output height.
pub const H3: usize = conv_out(H2, KH, 2, PH);
/// Flattened feature length (order c, w, h).
pub const FLAT: usize = C3 * W3 * H3;
/// Encoder output width.
pub const FEAT: usize = 128;
/// MLP width.
pub const HIDDEN: usize = 256;
/// LayerNorm epsilon.
pub const LN_EPS: f32 = 1e-5;
/// LeakyReLU negative slope.
pub const LEAKY_SLOPE: f32 = 0.01;

const _: () = {
    assert!(W1 == 36 && H1 == 6);
    assert!(W2 == 18 && H2 == 6);
    assert!(W3 == 9 && H3 == 3);
    assert!(FLAT == 432, "spec: flatten to 432");
};

/// Which observation a policy reads, declared by its model file through the input channels
/// of `conv1.weight` (`[4, 3 | 4, 5, 3]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ObsLayout {
    /// The paper's 3 x 36 x 6: distance map, elevation flow, azimuth flow.
    Paper,
    /// 4 x 36 x 6: the paper's channels, then the range change ([`OBS_C_RANGE`]).
    RangeFlow,
}

impl ObsLayout {
    /// Both layouts, the paper's first.
    pub const ALL: [ObsLayout; 2] = [ObsLayout::Paper, ObsLayout::RangeFlow];

    /// Input channels.
    pub const fn channels(self) -> usize {
        match self {
            ObsLayout::Paper => OBS_C,
            ObsLayout::RangeFlow => OBS_C_RANGE,
        }
    }

    /// The layout with `channels` input channels, if there is one.
    pub const fn from_channels(channels: usize) -> Option<ObsLayout> {
        match channels {
            OBS_C => Some(ObsLayout::Paper),
            OBS_C_RANGE => Some(ObsLayout::RangeFlow),
            _ => None,
        }
    }

    /// Whether a flow stage of `kind` gives what this layout reads: a range-flow policy
    /// needs the change of range, or no flow at all (the ablation); behind a 2-D estimator
    /// it would read zero, as if nothing moved along the line of sight.
    pub const fn accepts(self, kind: FlowKind) -> bool {
        !matches!((self, kind), (ObsLayout::RangeFlow, FlowKind::Image))
    }

    /// A short name for logs and reports: `paper-3x36x6` or `range-flow-4x36x6`.
    pub const fn name(self) -> &'static str {
        match self {
            ObsLayout::Paper => "paper-3x36x6",
            ObsLayout::RangeFlow => "range-flow-4x36x6",
        }
    }

    /// Every tensor's model-file name and shape (PyTorch's), in file order.
    pub const fn shapes(self) -> [(&'static str, &'static [u32]); 20] {
        let mut s = SHAPES_PAPER;
        if let ObsLayout::RangeFlow = self {
            s[0].1 = &[C1 as u32, OBS_C_RANGE as u32, KW as u32, KH as u32];
        }
        s
    }

    /// Bytes of a policy model file of this layout as [`PolicyWeights::encode`] writes it.
    pub const fn file_len(self) -> usize {
        let shapes = self.shapes();
        let mut len: usize = 0;
        let mut i = 0;
        while i < shapes.len() {
            let shape = shapes[i].1;
            let mut n = 1;
            let mut d = 0;
            while d < shape.len() {
                n *= shape[d] as usize;
                d += 1;
            }
            len = len.div_ceil(crate::model::TENSOR_ALIGN) * crate::model::TENSOR_ALIGN + 4 * n;
            i += 1;
        }
        let table = crate::model::HEADER_LEN + shapes.len() * crate::model::ENTRY_LEN;
        table.div_ceil(crate::model::DATA_ALIGN) * crate::model::DATA_ALIGN
            + len.div_ceil(crate::model::TENSOR_ALIGN) * crate::model::TENSOR_ALIGN
    }

    /// Number of parameters evaluated at run time.
    pub const fn params(self) -> usize {
        C1 * self.channels() * KW * KH
            + C1
            + C2 * C1 * KW * KH
            + C2
            + C3 * C2 * KW * KH
            + C3
            + FEAT * FLAT
            + 3 * FEAT
            + HIDDEN * (FEAT + STATE_LEN)
            + 3 * HIDDEN
            + HIDDEN * HIDDEN
            + 3 * HIDDEN
            + ACTION_LEN * HIDDEN
            + ACTION_LEN
    }
}

impl core::fmt::Display for ObsLayout {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// The paper layout's tensors, names and shapes, in file order.
const SHAPES_PAPER: [(&str, &[u32]); 20] = [
    ("conv1.weight", &[C1 as u32, OBS_C as u32, KW as u32, KH as u32]),
    ("conv1.bias", &[C1 as u32]),
    ("conv2.weight", &[C2 as u32, C1 as u32, KW as u32, KH as u32]),
    ("conv2.bias", &[C2 as u32]),
    ("conv3.weight", &[C3 as u32, C2 as u32, KW as u32, KH as u32]),
    ("conv3.bias", &[C3 as u32]),
    ("fc.weight", &[FEAT as u32, FLAT as u32]),
    ("fc.bias", &[FEAT as u32]),
    ("ln0.weight", &[FEAT as u32]),
    ("ln0.bias", &[FEAT as u32]),
    ("mlp1.weight", &[HIDDEN as u32, (FEAT + STATE_LEN) as u32]),
    ("mlp1.bias", &[HIDDEN as u32]),
    ("ln1.weight", &[HIDDEN as u32]),
    ("ln1.bias", &[HIDDEN as u32]),
    ("mlp2.weight", &[HIDDEN as u32, HIDDEN as u32]),
    ("mlp2.bias", &[HIDDEN as u32]),
    ("ln2.weight", &[HIDDEN as u32]),
    ("ln2.bias", &[HIDDEN as u32]),
    ("actor.weight", &[ACTION_LEN as u32, HIDDEN as u32]),
    ("actor.bias", &[ACTION_LEN as u32]),
];

/// Conv1's weights `[co][ci][kw][kh]`, as many input channels as the layout has.
#[derive(Clone, Debug, PartialEq)]
// No heap in the core to box into; the 240 bytes between the variants are nothing beside
// the policy's 1.3 MB.
#[allow(clippy::large_enum_variant)]
pub enum Conv1Weights {
    /// [`ObsLayout::Paper`].
    Paper([[[[f32; KH]; KW]; OBS_C]; C1]),
    /// [`ObsLayout::RangeFlow`].
    RangeFlow([[[[f32; KH]; KW]; OBS_C_RANGE]; C1]),
}

impl Conv1Weights {
    /// All zeros, for `layout`.
    pub const fn zero(layout: ObsLayout) -> Conv1Weights {
        match layout {
            ObsLayout::Paper => Conv1Weights::Paper([[[[0.0; KH]; KW]; OBS_C]; C1]),
            ObsLayout::RangeFlow => Conv1Weights::RangeFlow([[[[0.0; KH]; KW]; OBS_C_RANGE]; C1]),
        }
    }

    /// The layout these weights read.
    pub const fn layout(&self) -> ObsLayout {
        match self {
            Conv1Weights::Paper(_) => ObsLayout::Paper,
            Conv1Weights::RangeFlow(_) => ObsLayout::RangeFlow,
        }
    }

    /// Flat, in the model file's order.
    pub fn as_flat(&self) -> &[f32] {
        match self {
            Conv1Weights::Paper(w) => w.as_flattened().as_flattened().as_flattened(),
            Conv1Weights::RangeFlow(w) => w.as_flattened().as_flattened().as_flattened(),
        }
    }

    /// Flat and mutable, in the model file's order.
    pub fn as_flat_mut(&mut self) -> &mut [f32] {
        match self {
            Conv1Weights::Paper(w) => w.as_flattened_mut().as_flattened_mut().as_flattened_mut(),
            Conv1Weights::RangeFlow(w) => {
                w.as_flattened_mut().as_flattened_mut().as_flattened_mut()
            }
        }
    }
}

/// The policy's weights, in PyTorch's layouts (the names are those of the model file).
#[derive(Clone)]
#[allow(missing_docs)]
pub struct PolicyWeights {
    /// Conv1, whose input channels are the observation's layout.
    pub conv1_w: Conv1Weights,
    pub conv1_b: [f32; C1],
    pub conv2_w: [[[[f32; KH]; KW]; C1]; C2],
    pub conv2_b: [f32; C2],
    pub conv3_w: [[[[f32; KH]; KW]; C2]; C3],
    pub conv3_b: [f32; C3],
    pub fc_w: [[f32; FLAT]; FEAT],
    pub fc_b: [f32; FEAT],
    pub ln0_g: [f32; FEAT],
    pub ln0_b: [f32; FEAT],
    pub mlp1_w: [[f32; FEAT + STATE_LEN]; HIDDEN],
    pub mlp1_b: [f32; HIDDEN],
    pub ln1_g: [f32; HIDDEN],
    pub ln1_b: [f32; HIDDEN],
    pub mlp2_w: [[f32; HIDDEN]; HIDDEN],
    pub mlp2_b: [f32; HIDDEN],
    pub ln2_g: [f32; HIDDEN],
    pub ln2_b: [f32; HIDDEN],
    pub actor_w: [[f32; HIDDEN]; ACTION_LEN],
    pub actor_b: [f32; ACTION_LEN],
}

impl PolicyWeights {
    /// All zeros, the paper's layout (fill before use).
    pub const ZERO: PolicyWeights = PolicyWeights::zero(ObsLayout::Paper);

    /// All zeros, for `layout` (fill before use).
    pub const fn zero(layout: ObsLayout) -> PolicyWeights {
        let mut w = PolicyWeights::ZERO_PAPER;
        w.conv1_w = Conv1Weights::zero(layout);
        w
    }

    /// The observation these weights read.
    pub const fn layout(&self) -> ObsLayout {
        self.conv1_w.layout()
    }

    const ZERO_PAPER: PolicyWeights = PolicyWeights {
        conv1_w: Conv1Weights::zero(ObsLayout::Paper),
        conv1_b: [0.0; C1],
        conv2_w: [[[[0.0; KH]; KW]; C1]; C2],
        conv2_b: [0.0; C2],
        conv3_w: [[[[0.0; KH]; KW]; C2]; C3],
        conv3_b: [0.0; C3],
        fc_w: [[0.0; FLAT]; FEAT],
        fc_b: [0.0; FEAT],
        ln0_g: [0.0; FEAT],
        ln0_b: [0.0; FEAT],
        mlp1_w: [[0.0; FEAT + STATE_LEN]; HIDDEN],
        mlp1_b: [0.0; HIDDEN],
        ln1_g: [0.0; HIDDEN],
        ln1_b: [0.0; HIDDEN],
        mlp2_w: [[0.0; HIDDEN]; HIDDEN],
        mlp2_b: [0.0; HIDDEN],
        ln2_g: [0.0; HIDDEN],
        ln2_b: [0.0; HIDDEN],
        actor_w: [[0.0; HIDDEN]; ACTION_LEN],
        actor_b: [0.0; ACTION_LEN],
    };

    /// Every tensor as a flat mutable slice, in model-file order (PyTorch names).
    pub fn tensors_mut(&mut self) -> [(&'static str, &mut [f32]); 20] {
        [
            ("conv1.weight", self.conv1_w.as_flat_mut()),
            ("conv1.bias", &mut self.conv1_b),
            ("conv2.weight", self.conv2_w.as_flattened_mut().as_flattened_mut().as_flattened_mut()),
            ("conv2.bias", &mut self.conv2_b),
            ("conv3.weight", self.conv3_w.as_flattened_mut().as_flattened_mut().as_flattened_mut()),
            ("conv3.bias", &mut self.conv3_b),
            ("fc.weight", self.fc_w.as_flattened_mut()),
            ("fc.bias", &mut self.fc_b),
            ("ln0.weight", &mut self.ln0_g),
            ("ln0.bias", &mut self.ln0_b),
            ("mlp1.weight", self.mlp1_w.as_flattened_mut()),
            ("mlp1.bias", &mut self.mlp1_b),
            ("ln1.weight", &mut self.ln1_g),
            ("ln1.bias", &mut self.ln1_b),
            ("mlp2.weight", self.mlp2_w.as_flattened_mut()),
            ("mlp2.bias", &mut self.mlp2_b),
            ("ln2.weight", &mut self.ln2_g),
            ("ln2.bias", &mut self.ln2_b),
            ("actor.weight", self.actor_w.as_flattened_mut()),
            ("actor.bias", &mut self.actor_b),
        ]
    }

    /// Every tensor's model-file name and shape (PyTorch's), in file order, for these
    /// weights' layout.
    pub const fn shapes(&self) -> [(&'static str, &'static [u32]); 20] {
        self.layout().shapes()
    }

    /// Tensors carried in a policy file but not evaluated at run time (PPO's critic head
    /// and the action log-std); checked when present.
    pub const CARRIED: [(&'static str, &'static [u32]); 3] = [
        ("critic.weight", &[1, HIDDEN as u32]),
        ("critic.bias", &[1]),
        ("log_std", &[ACTION_LEN as u32]),
    ];

    /// Every tensor as a flat slice, in model-file order.
    pub fn tensors(&self) -> [(&'static str, &[f32]); 20] {
        [
            ("conv1.weight", self.conv1_w.as_flat()),
            ("conv1.bias", &self.conv1_b),
            ("conv2.weight", self.conv2_w.as_flattened().as_flattened().as_flattened()),
            ("conv2.bias", &self.conv2_b),
            ("conv3.weight", self.conv3_w.as_flattened().as_flattened().as_flattened()),
            ("conv3.bias", &self.conv3_b),
            ("fc.weight", self.fc_w.as_flattened()),
            ("fc.bias", &self.fc_b),
            ("ln0.weight", &self.ln0_g),
            ("ln0.bias", &self.ln0_b),
            ("mlp1.weight", self.mlp1_w.as_flattened()),
            ("mlp1.bias", &self.mlp1_b),
            ("ln1.weight", &self.ln1_g),
            ("ln1.bias", &self.ln1_b),
            ("mlp2.weight", self.mlp2_w.as_flattened()),
            ("mlp2.bias", &self.mlp2_b),
            ("ln2.weight", &self.ln2_g),
            ("ln2.bias", &self.ln2_b),
            ("actor.weight", self.actor_w.as_flattened()),
            ("actor.bias", &self.actor_b),
        ]
    }

    /// Bytes of the largest policy model file [`PolicyWeights::encode`] writes (the
    /// range-flow layout's): a buffer this long holds either layout.
    pub const MAX_FILE_LEN: usize = ObsLayout::RangeFlow.file_len();

    /// Bytes of these weights' model file ([`ObsLayout::file_len`]).
    pub const fn file_len(&self) -> usize {
        self.layout().file_len()
    }

    /// Bytes of the model file [`PolicyWeights::encode_naming`] writes for `flow_stage`.
    pub fn file_len_naming(&self, flow_stage: Option<&str>) -> usize {
        let Some(f) = flow_stage else { return self.file_len() };
        let len = [f.len() as u32];
        match crate::model::flow_stage_tensor(f, &len) {
            Some(t) => crate::model::encoded_len(&self.tensors_naming(t)),
            None => self.file_len(),
        }
    }

    /// The tensors [`PolicyWeights::encode`] writes, in model-file order.
    fn tensors_out(&self) -> [crate::model::TensorOut<'_>; 20] {
        let t = self.tensors();
        let shapes = self.shapes();
        core::array::from_fn(|i| crate::model::TensorOut {
            name: shapes[i].0,
            shape: shapes[i].1,
            data: t[i].1.into(),
        })
    }

    /// [`PolicyWeights::tensors_out`], then `stage` (a flow-stage declaration).
    fn tensors_naming<'a>(
        &'a self,
        stage: crate::model::TensorOut<'a>,
    ) -> [crate::model::TensorOut<'a>; 21] {
        let w = self.tensors_out();
        core::array::from_fn(|i| w.get(i).copied().unwrap_or(stage))
    }

    /// Writes the weights as a core policy model file into `out` (at least
    /// [`Self::file_len`] bytes); returns its length. No allocation.
    ///
    /// # Errors
    /// [`EncodeError::BufferTooSmall`](crate::model::EncodeError) for a short buffer.
    pub fn encode(&self, out: &mut [u8]) -> Result<usize, crate::model::EncodeError> {
        crate::model::encode(ModelKind::Policy, &self.tensors_out(), out)
    }

    /// [`PolicyWeights::encode`], the file also naming the flow stage the policy was
    /// trained behind ([`crate::model::ModelView::flow_stage`]) where `flow_stage` is given,
    /// as its last tensor. At least [`PolicyWeights::file_len_naming`] bytes.
    ///
    /// # Errors
    /// [`EncodeError::BufferTooSmall`](crate::model::EncodeError) for a short buffer,
    /// [`EncodeError::BadTensor`](crate::model::EncodeError) (index 20) for a name that is
    /// not 1 to [`crate::model::FLOW_STAGE_MAX`] printable ASCII bytes.
    pub fn encode_naming(
        &self,
        flow_stage: Option<&str>,
        out: &mut [u8],
    ) -> Result<usize, crate::model::EncodeError> {
        let Some(f) = flow_stage else { return self.encode(out) };
        let len = [f.len() as u32];
        let stage = crate::model::flow_stage_tensor(f, &len)
            .ok_or(crate::model::EncodeError::BadTensor { index: 20 })?;
        crate::model::encode(ModelKind::Policy, &self.tensors_naming(stage), out)
    }

    /// Loads the weights from a checked policy file: the kind, the layout (`conv1.weight`
    /// with 3 or 4 input channels; any other shape is refused against the paper's), every
    /// name and shape of [`ObsLayout::shapes`] (and of [`Self::CARRIED`] where present),
    /// every value finite.
    ///
    /// # Errors
    /// The first problem, as a [`ModelError`]; `self` may then be partly overwritten.
    pub fn load(&mut self, view: &ModelView<'_>) -> Result<(), ModelError> {
        if view.kind() != ModelKind::Policy.code() {
            return Err(ModelError::WrongKind {
                expected: ModelKind::Policy.code(),
                got: view.kind(),
            });
        }
        // A flow stage named badly is refused with the rest (the weights ignore it).
        view.flow_stage()?;
        for (name, shape) in Self::CARRIED {
            if view.find(name).is_some() {
                view.f32_tensor(name, shape4(shape))?;
            }
        }
        let layout = view
            .find("conv1.weight")
            .and_then(|t| ObsLayout::from_channels(t.shape[1] as usize))
            .unwrap_or(ObsLayout::Paper);
        if self.layout() != layout {
            self.conv1_w = Conv1Weights::zero(layout);
        }
        for ((name, shape), (_, dst)) in layout.shapes().iter().zip(self.tensors_mut()) {
            let t = view.f32_tensor(name, shape4(shape))?;
            for (d, v) in dst.iter_mut().zip(t.f32s()) {
                *d = v;
            }
        }
        Ok(())
    }

    /// Number of parameters evaluated at run time, the paper's layout
    /// ([`ObsLayout::params`] for the other).
    pub const PARAMS: usize = ObsLayout::Paper.params();
}

/// The policy input: `[channel][azimuth 36][elevation 6]`, channels in the range-flow
/// layout's order (a paper-layout policy reads the first [`OBS_C`]).
pub type Lidar = [[[f32; MAP_H]; MAP_W]; OBS_C_MAX];

/// The paper layout's channels of `lidar`.
fn paper_channels(lidar: &Lidar) -> [[[f32; MAP_H]; MAP_W]; OBS_C] {
    [lidar[0], lidar[1], lidar[2]]
}

/// Activations of one forward pass (no allocation; about 6 KiB).
#[derive(Clone)]
pub struct PolicyScratch {
    a1: [[[f32; H1]; W1]; C1],
    a2: [[[f32; H2]; W2]; C2],
    a3: [[[f32; H3]; W3]; C3],
    feat: [f32; FEAT],
    cat: [f32; FEAT + STATE_LEN],
    h1: [f32; HIDDEN],
    h2: [f32; HIDDEN],
}

impl Default for PolicyScratch {
    fn default() -> Self {
        Self::new()
    }
}

impl PolicyScratch {
    /// Zeroed.
    pub const fn new() -> Self {
        PolicyScratch {
            a1: [[[0.0; H1]; W1]; C1],
            a2: [[[0.0; H2]; W2]; C2],
            a3: [[[0.0; H3]; W3]; C3],
            feat: [0.0; FEAT],
            cat: [0.0; FEAT + STATE_LEN],
            h1: [0.0; HIDDEN],
            h2: [0.0; HIDDEN],
        }
    }
}

fn elu3<const C: usize, const W: usize, const H: usize>(a: &mut [[[f32; H]; W]; C]) {
    elu(a.as_flattened_mut().as_flattened_mut());
}

/// The layers after the convolutions, shared by both forward passes: flatten, encoder
/// linear + LayerNorm, concat the state, two LeakyReLU + LayerNorm layers, the actor. Each
/// `dense_*` runs one linear layer (weights and bias from `w` or the caller's layout).
#[allow(clippy::too_many_arguments)]
fn forward_tail(
    w: &PolicyWeights,
    s: &mut PolicyScratch,
    state: &[f32; STATE_LEN],
    dense_fc: impl FnOnce(&[f32; FLAT], &mut [f32; FEAT]),
    dense_mlp1: impl FnOnce(&[f32; FEAT + STATE_LEN], &mut [f32; HIDDEN]),
    dense_mlp2: impl FnOnce(&[f32; HIDDEN], &mut [f32; HIDDEN]),
    dense_actor: impl FnOnce(&[f32; HIDDEN], &mut [f32; ACTION_LEN]),
) -> [f32; ACTION_LEN] {
    let mut flat = [0.0f32; FLAT];
    flat.copy_from_slice(s.a3.as_flattened().as_flattened());
    dense_fc(&flat, &mut s.feat);
    layer_norm(&mut s.feat, &w.ln0_g, &w.ln0_b);
    s.cat[..FEAT].copy_from_slice(&s.feat);
    s.cat[FEAT..].copy_from_slice(state);
    dense_mlp1(&s.cat, &mut s.h1);
    leaky_relu(&mut s.h1);
    layer_norm(&mut s.h1, &w.ln1_g, &w.ln1_b);
    dense_mlp2(&s.h1, &mut s.h2);
    leaky_relu(&mut s.h2);
    layer_norm(&mut s.h2, &w.ln2_g, &w.ln2_b);
    let mut a = [0.0f32; ACTION_LEN];
    dense_actor(&s.h2, &mut a);
    a
}

/// The policy mean: the reference forward pass.
pub fn policy_forward_ref(
    w: &PolicyWeights,
    lidar: &Lidar,
    state: &[f32; STATE_LEN],
    s: &mut PolicyScratch,
) -> [f32; ACTION_LEN] {
    match &w.conv1_w {
        Conv1Weights::Paper(c) => conv2d_ref::<OBS_C, C1, MAP_W, MAP_H, W1, H1, 1, 1>(
            &paper_channels(lidar),
            c,
            &w.conv1_b,
            &mut s.a1,
        ),
        Conv1Weights::RangeFlow(c) => conv2d_ref::<OBS_C_RANGE, C1, MAP_W, MAP_H, W1, H1, 1, 1>(
            lidar, c, &w.conv1_b, &mut s.a1,
        ),
    }
    elu3(&mut s.a1);
    conv2d_ref::<C1, C2, W1, H1, W2, H2, 2, 1>(&s.a1, &w.conv2_w, &w.conv2_b, &mut s.a2);
    elu3(&mut s.a2);
    conv2d_ref::<C2, C3, W2, H2, W3, H3, 2, 2>(&s.a2, &w.conv3_w, &w.conv3_b, &mut s.a3);
    elu3(&mut s.a3);
    forward_tail(
        w,
        s,
        state,
        |x, y| dense_ref(x, &w.fc_w, &w.fc_b, y),
        |x, y| dense_ref(x, &w.mlp1_w, &w.mlp1_b, y),
        |x, y| dense_ref(x, &w.mlp2_w, &w.mlp2_b, y),
        |x, y| dense_ref(x, &w.actor_w, &w.actor_b, y),
    )
}

fn transpose<const I: usize, const O: usize>(w: &[[f32; I]; O], t: &mut [[f32; O]; I]) {
    for o in 0..O {
        for i in 0..I {
            t[i][o] = w[o][i];
        }
    }
}

/// Conv1's weights transposed for [`conv2d_co`], per layout.
#[derive(Clone)]
#[allow(clippy::large_enum_variant)] // as `Conv1Weights`
enum Conv1T {
    Paper([[[[f32; C1]; KH]; KW]; OBS_C]),
    RangeFlow([[[[f32; C1]; KH]; KW]; OBS_C_RANGE]),
}

/// The policy prepared for fast inference: dense weights transposed once, kernels that give
/// the reference's bits ([`policy_forward_ref`]) several times faster.
#[derive(Clone)]
pub struct Policy {
    w: PolicyWeights,
    conv1_t: Conv1T,
    conv2_t: [[[[f32; C2]; KH]; KW]; C1],
    conv3_t: [[[[f32; C3]; KH]; KW]; C2],
    fc_t: [[[f32; DENSE_BLOCK]; FLAT]; FEAT / DENSE_BLOCK],
    mlp1_t: [[[f32; DENSE_BLOCK]; FEAT + STATE_LEN]; HIDDEN / DENSE_BLOCK],
    mlp2_t: [[[f32; DENSE_BLOCK]; HIDDEN]; HIDDEN / DENSE_BLOCK],
    actor_t: [[f32; ACTION_LEN]; HIDDEN],
    s: PolicyScratch,
}

impl Policy {
    /// Prepares `w` (about 1.3 MB: keep it in a `static` or a `Box`).
    pub fn prepare(w: &PolicyWeights, out: &mut Policy) {
        out.w = w.clone();
        out.transpose_all();
    }

    /// Loads the weights of a checked policy file in place (see [`PolicyWeights::load`])
    /// and prepares them, without a second copy of the weights.
    ///
    /// # Errors
    /// The first problem, as a [`ModelError`]; the policy must not be used then.
    pub fn load(&mut self, view: &ModelView<'_>) -> Result<(), ModelError> {
        self.w.load(view)?;
        self.transpose_all();
        Ok(())
    }

    fn transpose_all(&mut self) {
        let w = &self.w;
        self.conv1_t = match &w.conv1_w {
            Conv1Weights::Paper(c) => {
                let mut t = [[[[0.0; C1]; KH]; KW]; OBS_C];
                conv_weights_t(c, &mut t);
                Conv1T::Paper(t)
            }
            Conv1Weights::RangeFlow(c) => {
                let mut t = [[[[0.0; C1]; KH]; KW]; OBS_C_RANGE];
                conv_weights_t(c, &mut t);
                Conv1T::RangeFlow(t)
            }
        };
        conv_weights_t(&w.conv2_w, &mut self.conv2_t);
        conv_weights_t(&w.conv3_w, &mut self.conv3_t);
        block_weights(&w.fc_w, &mut self.fc_t);
        block_weights(&w.mlp1_w, &mut self.mlp1_t);
        block_weights(&w.mlp2_w, &mut self.mlp2_t);
        transpose(&w.actor_w, &mut self.actor_t);
    }

    /// All zeros, to be filled by [`Policy::prepare`].
    pub const ZERO: Policy = Policy {
        w: PolicyWeights::ZERO,
        conv1_t: Conv1T::Paper([[[[0.0; C1]; KH]; KW]; OBS_C]),
        conv2_t: [[[[0.0; C2]; KH]; KW]; C1],
        conv3_t: [[[[0.0; C3]; KH]; KW]; C2],
        fc_t: [[[0.0; DENSE_BLOCK]; FLAT]; FEAT / DENSE_BLOCK],
        mlp1_t: [[[0.0; DENSE_BLOCK]; FEAT + STATE_LEN]; HIDDEN / DENSE_BLOCK],
        mlp2_t: [[[0.0; DENSE_BLOCK]; HIDDEN]; HIDDEN / DENSE_BLOCK],
        actor_t: [[0.0; ACTION_LEN]; HIDDEN],
        s: PolicyScratch::new(),
    };

    /// The observation this policy reads.
    pub const fn layout(&self) -> ObsLayout {
        self.w.layout()
    }

    /// The policy mean for one observation; the same bits as [`policy_forward_ref`].
    pub fn forward(&mut self, lidar: &Lidar, state: &[f32; STATE_LEN]) -> [f32; ACTION_LEN] {
        let (w, s) = (&self.w, &mut self.s);
        match &self.conv1_t {
            Conv1T::Paper(t) => conv2d_co::<OBS_C, C1, MAP_W, MAP_H, W1, H1, 1, 1>(
                &paper_channels(lidar),
                t,
                &w.conv1_b,
                &mut s.a1,
            ),
            Conv1T::RangeFlow(t) => conv2d_co::<OBS_C_RANGE, C1, MAP_W, MAP_H, W1, H1, 1, 1>(
                lidar, t, &w.conv1_b, &mut s.a1,
            ),
        }
        elu3(&mut s.a1);
        conv2d_co::<C1, C2, W1, H1, W2, H2, 2, 1>(&s.a1, &self.conv2_t, &w.conv2_b, &mut s.a2);
        elu3(&mut s.a2);
        conv2d_co::<C2, C3, W2, H2, W3, H3, 2, 2>(&s.a2, &self.conv3_t, &w.conv3_b, &mut s.a3);
        elu3(&mut s.a3);
        forward_tail(
            w,
            s,
            state,
            |x, y| dense_blocked(x, &self.fc_t, &w.fc_b, y),
            |x, y| dense_blocked(x, &self.mlp1_t, &w.mlp1_b, y),
            |x, y| dense_blocked(x, &self.mlp2_t, &w.mlp2_b, y),
            |x, y| dense_t(x, &self.actor_t, &w.actor_b, y),
        )
    }
}

#[cfg(test)]
mod tests;
