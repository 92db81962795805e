//! The policy network on the training side (tch), exactly the core's architecture
//! (`p2m_core::nn`, spec section 6): three [5, 3] convolutions with ELU (zero padding, as
//! the reference), flatten in c-w-h order, 432 -> 128 + LayerNorm, the 9 state values
//! concatenated, two 256-wide LeakyReLU + LayerNorm layers and the 3-wide mean head.
//! Variables carry the model file's names (`conv1.weight`, ...), so export is a copy.

use p2m_core::dims::{MAP_H, MAP_W};
use p2m_core::model::{encode, encoded_len, ModelKind, TensorOut};
use p2m_core::nn::{
    Conv1Weights, ObsLayout, PolicyWeights, ACTION_LEN, FEAT, HIDDEN, LEAKY_SLOPE, LN_EPS,
    OBS_C_MAX, PH, PW, STATE_LEN,
};
use std::collections::HashMap;

use tch::nn::{self, Init};
use tch::{Device, Kind, Tensor};

/// The largest difference allowed between this network's forward pass (libtorch) and the
/// core's (`p2m_core::nn::Policy`) on the same weights and inputs, m/s^2: both are f32 with
/// different summation orders; measured worst cases are about 6e-6. The one tolerance for
/// the trainer-to-core export, used by its test and checked on every export.
pub const TCH_VS_CORE_M_S2: f64 = 1e-4;

/// The float policy.
pub struct PolicyNet {
    /// The parameters (names as in the model file).
    pub vs: nn::VarStore,
    vars: HashMap<String, Tensor>,
    /// The last-action inputs are held at zero weight: the student cannot copy its own
    /// last command (causal confusion in imitation, where the expert's last command
    /// predicts its next one).
    pub ignore_last_action: bool,
    state_mask: Tensor,
    input_scale: Tensor,
    layout: ObsLayout,
}

/// Fixed per-channel scales applied to the LiDAR input before the first convolution in
/// training and folded into its weights on export (the exported network is the same
/// function of the core's unscaled input): distance map 1, elevation flow 5, azimuth flow
/// 0.15, about the inverse standard deviations of the channels in the behaviour-cloning
/// data (0.34, 0.18, 6.8). Without them the azimuth flow's large values (up to 60) take
/// Adam's fixed step sizes as 40x larger function changes and the network overfits them.
/// The range-flow layout's fourth channel (range change / 2.5 m) takes 3: a mover nearing
/// at 1.5 m/s, the movers' rms speed along the line of sight, reads -0.3.
pub const INPUT_SCALE: [f32; OBS_C_MAX] = [1.0, 5.0, 0.15, 3.0];

/// Where the last action sits in the state input.
pub const LAST_ACTION_AT: usize = 6;

/// `(name, shape, fan_in)` of every parameter, in model-file order.
fn params(layout: ObsLayout) -> Vec<(&'static str, Vec<i64>, i64)> {
    layout
        .shapes()
        .iter()
        .map(|(name, shape)| {
            let s: Vec<i64> = shape.iter().map(|&d| i64::from(d)).collect();
            let fan_in = if s.len() > 1 { s[1..].iter().product() } else { 0 };
            (*name, s, fan_in)
        })
        .collect()
}

impl PolicyNet {
    /// A new network on `device`, initialised from `seed` as PyTorch initialises conv and
    /// linear layers (uniform +-1/sqrt(fan_in)), LayerNorm at (1, 0), the mean head 100x
    /// smaller (the reference's 0.01-gain actor), log-std 0 (sigma 1 m/s^2, the reference's).
    /// The paper's observation layout.
    pub fn new(seed: i64, device: Device) -> Self {
        Self::with_layout(seed, device, ObsLayout::Paper)
    }

    /// As [`PolicyNet::new`], reading the observation `layout`.
    pub fn with_layout(seed: i64, device: Device, layout: ObsLayout) -> Self {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let mut fan = 0i64;
        for (name, shape, fan_in) in params(layout) {
            let (layer, what) = name.split_once('.').unwrap_or((name, ""));
            if fan_in > 0 {
                fan = fan_in;
            }
            let bound = 1.0 / (fan.max(1) as f64).sqrt();
            let scale = if layer == "actor" { 0.01 } else { 1.0 };
            let init = if layer.starts_with("ln") {
                Init::Const(if what == "weight" { 1.0 } else { 0.0 })
            } else {
                Init::Uniform { lo: -bound * scale, up: bound * scale }
            };
            let _ = (&root / layer).var(what, &shape, init);
        }
        // PPO's critic head and action log-std, carried in the model file, not run in flight.
        let bound = 1.0 / (HIDDEN as f64).sqrt();
        let _ = (&root / "critic").var(
            "weight",
            &[1, HIDDEN as i64],
            Init::Uniform { lo: -bound, up: bound },
        );
        let _ = (&root / "critic").var("bias", &[1], Init::Const(0.0));
        let _ = root.var("log_std", &[ACTION_LEN as i64], Init::Const(0.0));
        let vars = vs.variables();
        let mask: Vec<f32> =
            (0..STATE_LEN).map(|i| if i < LAST_ACTION_AT { 1.0 } else { 0.0 }).collect();
        let state_mask = Tensor::from_slice(&mask).to_device(device);
        let c = layout.channels();
        let input_scale =
            Tensor::from_slice(&INPUT_SCALE[..c]).view([1, c as i64, 1, 1]).to_device(device);
        PolicyNet { vs, vars, ignore_last_action: false, state_mask, input_scale, layout }
    }

    /// The observation layout it reads.
    pub fn layout(&self) -> ObsLayout {
        self.layout
    }

    fn get(&self, name: &str) -> Tensor {
        self.vars.get(name).map(Tensor::shallow_clone).unwrap_or_else(|| {
            // Every name is created in `new`; a missing one is a programming error.
            unreachable!("policy variable {name} missing")
        })
    }

    /// The shared trunk's 256 features for `lidar` `[N, 4, 36, 6]` (the core's `Lidar`, of
    /// which it reads its layout's channels) and `state` `[N, 9]`.
    pub fn trunk(&self, lidar: &Tensor, state: &Tensor) -> Tensor {
        let lidar = lidar.narrow(1, 0, self.layout.channels() as i64);
        let conv = |x: &Tensor, l: &str, stride: [i64; 2]| {
            x.conv2d(
                &self.get(&format!("{l}.weight")),
                Some(&self.get(&format!("{l}.bias"))),
                stride,
                [PW as i64, PH as i64],
                [1, 1],
                1,
            )
            .elu()
        };
        let ln = |x: &Tensor, l: &str, n: usize| {
            x.layer_norm(
                [n as i64],
                Some(&self.get(&format!("{l}.weight"))),
                Some(&self.get(&format!("{l}.bias"))),
                f64::from(LN_EPS),
                false,
            )
        };
        let x = conv(&(lidar * &self.input_scale), "conv1", [1, 1]);
        let x = conv(&x, "conv2", [2, 1]);
        let x = conv(&x, "conv3", [2, 2]);
        let x = x.flatten(1, -1);
        let x = ln(&self.linear(&x, "fc"), "ln0", FEAT);
        let state =
            if self.ignore_last_action { state * &self.state_mask } else { state.shallow_clone() };
        let x = Tensor::cat(&[x, state], 1);
        let act = |x: Tensor| x.maximum(&(&x * f64::from(LEAKY_SLOPE)));
        let x = ln(&act(self.linear(&x, "mlp1")), "ln1", HIDDEN);
        ln(&act(self.linear(&x, "mlp2")), "ln2", HIDDEN)
    }

    fn linear(&self, x: &Tensor, l: &str) -> Tensor {
        x.linear(&self.get(&format!("{l}.weight")), Some(&self.get(&format!("{l}.bias"))))
    }

    /// The mean action for `lidar` `[N, 4, 36, 6]` and `state` `[N, 9]`: `[N, 3]`, m/s^2.
    pub fn forward(&self, lidar: &Tensor, state: &Tensor) -> Tensor {
        self.linear(&self.trunk(lidar, state), "actor")
    }

    /// The critic's value of the trunk's features `[N, 256]`: `[N]`.
    pub fn value(&self, trunk: &Tensor) -> Tensor {
        self.linear(trunk, "critic").squeeze_dim(1)
    }

    /// The mean head of the trunk's features.
    pub fn mean(&self, trunk: &Tensor) -> Tensor {
        self.linear(trunk, "actor")
    }

    /// The action log standard deviation `[3]`.
    pub fn log_std(&self) -> Tensor {
        self.get("log_std")
    }

    /// The weights in the core's layout.
    ///
    /// # Errors
    /// A tensor could not be read back.
    pub fn weights(&self) -> Result<Box<PolicyWeights>, String> {
        let mut w = Box::new(PolicyWeights::zero(self.layout));
        for (name, dst) in w.tensors_mut() {
            let t = self.get(name).detach().to_device(Device::Cpu).to_kind(Kind::Float);
            let v = Vec::<f32>::try_from(t.flatten(0, -1)).map_err(|e| format!("{name}: {e}"))?;
            if v.len() != dst.len() {
                return Err(format!("{name}: {} values, the core wants {}", v.len(), dst.len()));
            }
            dst.copy_from_slice(&v);
        }
        let fold = |ch: &mut [[f32; p2m_core::nn::KH]; p2m_core::nn::KW], s: f32| {
            ch.as_flattened_mut().iter_mut().for_each(|x| *x *= s)
        };
        match &mut w.conv1_w {
            Conv1Weights::Paper(c) => c
                .iter_mut()
                .for_each(|out| out.iter_mut().zip(INPUT_SCALE).for_each(|(ch, s)| fold(ch, s))),
            Conv1Weights::RangeFlow(c) => c
                .iter_mut()
                .for_each(|out| out.iter_mut().zip(INPUT_SCALE).for_each(|(ch, s)| fold(ch, s))),
        }
        if self.ignore_last_action {
            for row in &mut w.mlp1_w {
                for x in &mut row[FEAT + LAST_ACTION_AT..] {
                    *x = 0.0;
                }
            }
        }
        Ok(w)
    }

    /// The core model file of these weights, with the critic head and the log-std carried
    /// (checked by the core's loader, not run in flight), naming `flow_stage` as the flow
    /// stage it was trained behind ([`p2m_core::model::ModelView::flow_stage`]; pass the
    /// trainer's `flow` through [`p2m_core::flow::declared_flow_stage`]).
    ///
    /// # Errors
    /// The weights could not be read or encoded (a non-finite value is refused by the
    /// loader, which this checks), or `flow_stage` is not a name a file can carry.
    pub fn model_file(&self, flow_stage: &str) -> Result<Vec<u8>, String> {
        let stage_len = [flow_stage.len() as u32];
        let stage =
            p2m_core::model::flow_stage_tensor(flow_stage, &stage_len).ok_or_else(|| {
                format!("flow stage {flow_stage:?}: not a name a model file can carry")
            })?;
        let w = self.weights()?;
        let carried: Vec<Vec<f32>> = PolicyWeights::CARRIED
            .iter()
            .map(|(name, _)| {
                let t = self.get(name).detach().to_device(Device::Cpu).to_kind(Kind::Float);
                Vec::<f32>::try_from(t.flatten(0, -1)).map_err(|e| format!("{name}: {e}"))
            })
            .collect::<Result<_, _>>()?;
        let t = w.tensors();
        let shapes = w.shapes();
        let mut list: Vec<TensorOut<'_>> = shapes
            .iter()
            .zip(t.iter())
            .map(|((name, shape), (_, data))| TensorOut { name, shape, data: (*data).into() })
            .collect();
        for ((name, shape), data) in PolicyWeights::CARRIED.iter().zip(&carried) {
            list.push(TensorOut { name, shape, data: data.as_slice().into() });
        }
        list.push(stage);
        let mut buf = vec![0u8; encoded_len(&list)];
        let n = encode(ModelKind::Policy, &list, &mut buf).map_err(|e| format!("encode: {e:?}"))?;
        buf.truncate(n);
        let mut check = Box::new(PolicyWeights::ZERO);
        let view = p2m_core::model::ModelView::parse(&buf).map_err(|e| e.to_string())?;
        check.load(&view).map_err(|e| e.to_string())?;
        Ok(buf)
    }
}

/// The input sizes the forward pass takes (the core's `Lidar`, every channel).
pub const LIDAR_SHAPE: [i64; 4] = [-1, OBS_C_MAX as i64, MAP_W as i64, MAP_H as i64];
/// The state input's width.
pub const STATE_WIDTH: i64 = STATE_LEN as i64;
/// The action's width.
pub const ACTION_WIDTH: i64 = ACTION_LEN as i64;
