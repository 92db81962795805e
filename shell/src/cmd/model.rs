//! `p2m model`: import, export and run policy models.

use std::path::{Path, PathBuf};

use p2m_core::model::{ModelView, MAGIC};
use p2m_core::nn::{Lidar, ObsLayout, Policy, PolicyWeights, ACTION_LEN, OBS_C_MAX, STATE_LEN};
use p2m_tract::policy as onnx;

use crate::npy;

/// Import, export and run policy models (core model files and ONNX).
#[derive(clap::Subcommand)]
pub enum Cmd {
    /// Convert an ONNX policy with the released P2M architecture (for example a
    /// torch.onnx.export of a P2M checkpoint at opset 17) into a core model file.
    Import {
        /// The ONNX file.
        #[arg(value_name = "IN.onnx")]
        input: PathBuf,
        /// The core model file to write.
        #[arg(long, value_name = "OUT")]
        out: PathBuf,
        /// The flow stage the policy was trained behind, for the file to declare (as
        /// `--flow` names one: `association-rigid-7`, `none`, `block`, or `network` for an
        /// int8 flow network); ONNX does not carry it.
        #[arg(long, value_name = "NAME")]
        flow_stage: Option<String>,
    },
    /// Print the flow stage a policy model file declares it was trained behind; with
    /// --set, write the file declaring NAME (every other tensor kept, byte for byte, in
    /// its order; the declaration last, as the trainer writes it).
    FlowStage {
        /// The core model file.
        #[arg(value_name = "FILE")]
        input: PathBuf,
        /// The flow stage to declare (as `--flow` names one: `association-rigid-7`,
        /// `none`, `block`, or `network` for an int8 flow network).
        #[arg(long, value_name = "NAME")]
        set: Option<String>,
        /// Where to write it (default: FILE itself); only with --set.
        #[arg(long, value_name = "OUT", requires = "set")]
        out: Option<PathBuf>,
    },
    /// Write a core policy model file as ONNX (opset 17).
    Export {
        /// The core model file.
        #[arg(value_name = "IN")]
        input: PathBuf,
        /// The ONNX file to write.
        #[arg(long, value_name = "OUT.onnx")]
        out: PathBuf,
    },
    /// Run a policy on a batch of observations.
    Run {
        /// A core model file or an ONNX policy.
        #[arg(value_name = "MODEL")]
        model: PathBuf,
        /// Observations, f32 .npy of shape N x C x 36 x 6, C the model's layout: 3 (the
        /// paper's) or 4 (range flow).
        #[arg(long, value_name = "L.npy")]
        lidar: PathBuf,
        /// States, f32 .npy of shape N x 9.
        #[arg(long, value_name = "S.npy")]
        state: PathBuf,
        /// Actions to write, f32 .npy of shape N x 3.
        #[arg(long, value_name = "A.npy")]
        out: PathBuf,
        /// core: the no_std core's kernels; onnx: the float ONNX model through tract-onnx.
        #[arg(long, value_enum, default_value = "core")]
        backend: Backend,
    },
}

/// Which implementation runs the policy.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Backend {
    /// p2m-core's kernels.
    Core,
    /// tract-onnx on the ONNX graph.
    Onnx,
}

/// `name` where it is a flow stage a policy file may declare
/// ([`p2m_core::flow::declared_flow_stage`]'s names, `network` among them).
fn known_flow_stage(name: &str) -> Result<&str, String> {
    if p2m_core::flow::flow_stage_known(name) {
        Ok(name)
    } else {
        Err(format!(
            "flow stage {name:?}: one of an association stage (association-rigid-7, \
             association, ...), none, block or network (a file is declared as network)"
        ))
    }
}

/// The model file of `view` (a policy) with every tensor but a flow-stage declaration
/// kept, in order, then `name` declared.
fn declaring(view: &ModelView<'_>, name: &str) -> Result<Vec<u8>, String> {
    use p2m_core::model::{encode, encoded_len, Dtype, TensorData, TensorOut, FLOW_STAGE_TENSOR};
    let kind = p2m_core::model::ModelKind::Policy;
    if view.kind() != kind.code() {
        return Err(format!("model kind {}: only a policy declares a flow stage", view.kind()));
    }
    enum Owned {
        F32(Vec<f32>),
        I8(Vec<i8>),
        I32(Vec<i32>),
    }
    let mut kept: Vec<(String, Vec<u32>, Owned)> = Vec::new();
    for i in 0..view.len() {
        let t = view.entry(i).map_err(|e| e.to_string())?;
        if t.name() == FLOW_STAGE_TENSOR {
            continue;
        }
        let data = match t.dtype {
            Dtype::F32 => Owned::F32(t.f32s().collect()),
            Dtype::I8 => Owned::I8(t.i8s().collect()),
            Dtype::I32 => Owned::I32(t.i32s().collect()),
            other => return Err(format!("tensor '{}': element type {other:?}", t.name())),
        };
        kept.push((t.name().to_string(), t.shape[..usize::from(t.rank)].to_vec(), data));
    }
    let stage_len = [name.len() as u32];
    let stage = p2m_core::model::flow_stage_tensor(name, &stage_len)
        .ok_or_else(|| format!("flow stage {name:?}: not a name a model file can carry"))?;
    let mut list: Vec<TensorOut<'_>> = kept
        .iter()
        .map(|(n, shape, d)| TensorOut {
            name: n,
            shape,
            data: match d {
                Owned::F32(v) => TensorData::F32(v),
                Owned::I8(v) => TensorData::I8(v),
                Owned::I32(v) => TensorData::I32(v),
            },
        })
        .collect();
    list.push(stage);
    let mut buf = vec![0u8; encoded_len(&list)];
    let n = encode(kind, &list, &mut buf).map_err(|e| e.to_string())?;
    buf.truncate(n);
    let mut check = Box::new(PolicyWeights::ZERO);
    let v = ModelView::parse(&buf).map_err(|e| e.to_string())?;
    check.load(&v).map_err(|e| e.to_string())?;
    Ok(buf)
}

fn read(path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), String> {
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// Loads policy weights from a core model file or an ONNX file (by magic).
pub fn load_weights(path: &Path) -> Result<Box<PolicyWeights>, String> {
    let bytes = read(path)?;
    if bytes.starts_with(&MAGIC) {
        let view = ModelView::parse(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut w = Box::new(PolicyWeights::ZERO);
        w.load(&view).map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(w)
    } else {
        onnx::import(&bytes).map_err(|e| format!("{}: {e}", path.display()))
    }
}

fn read_npy(path: &Path, tail: &[u64]) -> Result<(usize, Vec<f32>), String> {
    let bytes = read(path)?;
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| format!("{}: {e}", path.display()))?;
    let shape = npy.shape().to_vec();
    if shape.len() != tail.len() + 1 || shape[1..] != *tail {
        return Err(format!(
            "{}: shape {shape:?}, expected [N, {}]",
            path.display(),
            tail.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")
        ));
    }
    let data =
        npy.into_vec::<f32>().map_err(|e| format!("{}: {e} (f32 expected)", path.display()))?;
    Ok((shape[0] as usize, data))
}

/// Runs the command.
pub fn run(cmd: &Cmd) -> Result<(), String> {
    match cmd {
        Cmd::Import { input, out, flow_stage } => {
            let w = onnx::import(&read(input)?).map_err(|e| format!("{}: {e}", input.display()))?;
            let f = flow_stage.as_deref().map(known_flow_stage).transpose()?;
            let mut buf = vec![0u8; w.file_len_naming(f)];
            let n = w.encode_naming(f, &mut buf).map_err(|e| format!("--flow-stage: {e}"))?;
            buf.truncate(n);
            write(out, &buf)?;
            println!("imported {} ({}) into {}", input.display(), w.layout(), out.display());
        }
        Cmd::FlowStage { input, set, out } => {
            let bytes = read(input)?;
            let view = ModelView::parse(&bytes).map_err(|e| format!("{}: {e}", input.display()))?;
            let kind = p2m_core::model::ModelKind::Policy.code();
            if view.kind() != kind {
                return Err(format!(
                    "{}: model kind {}, not a policy (only a policy declares a flow stage)",
                    input.display(),
                    view.kind()
                ));
            }
            let Some(name) = set else {
                match view.flow_stage().map_err(|e| format!("{}: {e}", input.display()))? {
                    Some(d) => println!("{d}"),
                    None => println!("(none declared)"),
                }
                return Ok(());
            };
            // A malformed declaration is replaced, not refused: this is how it is mended.
            let name = known_flow_stage(name)?;
            let out = out.as_deref().unwrap_or(input);
            write(out, &declaring(&view, name).map_err(|e| format!("{}: {e}", input.display()))?)?;
            println!("{} declares flow stage {name}", out.display());
        }
        Cmd::Export { input, out } => {
            let w = load_weights(input)?;
            write(out, &onnx::export(&w))?;
            println!("exported {} ({}) to {}", input.display(), w.layout(), out.display());
        }
        Cmd::Run { model, lidar, state, out, backend } => {
            enum Runner {
                Core(Box<Policy>),
                Onnx(onnx::TractPolicy),
            }
            let runner = match backend {
                Backend::Core => {
                    let w = load_weights(model)?;
                    let mut p = Box::new(Policy::ZERO);
                    Policy::prepare(&w, &mut p);
                    Runner::Core(p)
                }
                Backend::Onnx => {
                    let bytes = read(model)?;
                    let onnx_bytes = if bytes.starts_with(&MAGIC) {
                        onnx::export(&*load_weights(model)?)
                    } else {
                        bytes
                    };
                    Runner::Onnx(
                        onnx::TractPolicy::load(&onnx_bytes)
                            .map_err(|e| format!("{}: {e:#}", model.display()))?,
                    )
                }
            };
            let layout: ObsLayout = match &runner {
                Runner::Core(p) => p.layout(),
                Runner::Onnx(t) => t.layout(),
            };
            let c = layout.channels();
            let (n, l) = read_npy(lidar, &[c as u64, 36, 6])
                .map_err(|e| format!("{e} ({} reads the {layout} layout)", model.display()))?;
            let (m, s) = read_npy(state, &[STATE_LEN as u64])?;
            if n != m {
                return Err(format!(
                    "{} has {n} observations, {} has {m}",
                    lidar.display(),
                    state.display()
                ));
            }
            let per = c * 36 * 6;
            let obs = |i: usize| -> (Lidar, [f32; STATE_LEN]) {
                let mut o: Lidar = [[[0.0; 6]; 36]; OBS_C_MAX];
                o.as_flattened_mut().as_flattened_mut()[..per]
                    .copy_from_slice(&l[i * per..(i + 1) * per]);
                (o, s[i * STATE_LEN..(i + 1) * STATE_LEN].try_into().expect("length checked"))
            };
            let mut actions = Vec::with_capacity(n * ACTION_LEN);
            match runner {
                Runner::Core(mut p) => {
                    for i in 0..n {
                        let (o, st) = obs(i);
                        actions.extend(p.forward(&o, &st));
                    }
                }
                Runner::Onnx(t) => {
                    for i in 0..n {
                        let (o, st) = obs(i);
                        actions.extend(
                            t.run(&o, &st).map_err(|e| format!("{}: {e:#}", model.display()))?,
                        );
                    }
                }
            }
            npy::write_f32(out, &[n as u64, ACTION_LEN as u64], &actions)?;
            println!("{n} actions written to {}", out.display());
        }
    }
    Ok(())
}
