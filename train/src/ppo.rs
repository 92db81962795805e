//! PPO fine-tuning with the paper's reward (spec sections 7-9) on vectorised training
//! environments.
//!
//! Each environment is a [`GridEnv`] (the reference's training sensor: one ray per fine
//! cell) whose grid goes through the core's own stages: the distance map
//! ([`DistanceMap::from_fine`]) and the flow stage with the student's flow estimator (the
//! shipped int8 network, or none for the ablation), so the policy sees in training the
//! same function of the hits it sees in flight. The reward is the sim crate's terms with
//! the spec's weights (`r_dobs` by the paper's convention, the release's, or off for the
//! ablations); the terminations are the sim crate's, and reaching the goal ends an episode
//! too (bootstrapped like a truncation, so arriving is never worse than loitering).
//!
//! The PPO settings follow the reference (clip 0.1 for ratio and value, entropy 1e-3,
//! GAE 0.99 / 0.95, 4 epochs, advantages normalised per batch, Huber(10) value loss on
//! returns normalised by running statistics, policy loss times the action size, gradient
//! norm clipped at 5); on top, to keep a warm-started student from forgetting, a critic
//! warm-up (the critic alone learns for the first iterations) and an imitation term on
//! the aggregated DAgger data.

use indicatif::ProgressBar;
use p2m_core::dims::{MAP_H, MAP_W};
use p2m_core::flow::FlowStage;
use p2m_core::image::{DistanceMap, FlowFrame};
use p2m_core::nn::{ACTION_LEN, STATE_LEN};
use p2m_core::pipeline::{state_input, A_REF_M_S2};
use p2m_sim::env::GridEnv;
use p2m_sim::reward::{DobsConvention, Terms, WEIGHTS};
use p2m_sim::scenario::Scenario;
use serde::{Deserialize, Serialize};
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor};

use crate::imitation::{FlowSpec, StudentFlow, LIDAR_LEN};
use crate::policynet::{PolicyNet, ACTION_WIDTH, LIDAR_SHAPE, STATE_WIDTH};

/// PPO's settings.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Ppo {
    /// Environment frames in all.
    pub frames: usize,
    /// Environments stepped together.
    pub envs: usize,
    /// Frames per environment per iteration (the reference's `train_every`).
    pub horizon: usize,
    /// Passes over each batch.
    pub epochs: usize,
    /// Minibatches per pass.
    pub minibatches: usize,
    /// Ratio and value clip.
    pub clip: f64,
    /// Entropy coefficient.
    pub entropy: f64,
    /// Discount.
    pub gamma: f64,
    /// GAE lambda.
    pub lambda: f64,
    /// Adam learning rate.
    pub lr: f64,
    /// Initial action log-std (the reference starts at 0 from scratch; a warm start wants
    /// less exploration noise).
    pub log_std: f64,
    /// Iterations in which only the critic learns.
    pub critic_warmup: usize,
    /// Weight of the imitation loss on the aggregated data (0: pure PPO).
    pub bc_weight: f64,
    /// `r_dobs`: "paper", "release" (the authors' code's sign) or "off".
    pub dobs: String,
}

impl Ppo {
    /// The `r_dobs` convention and weight.
    ///
    /// # Errors
    /// An unknown name.
    pub fn dobs(&self) -> Result<(DobsConvention, f64), String> {
        match self.dobs.as_str() {
            "paper" => Ok((DobsConvention::Paper, WEIGHTS.dobs)),
            "release" => Ok((DobsConvention::Release, WEIGHTS.dobs)),
            "off" => Ok((DobsConvention::Paper, 0.0)),
            o => Err(format!("ppo.dobs: \"paper\", \"release\" or \"off\", got \"{o}\"")),
        }
    }
}

/// What an iteration measured.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct IterLog {
    /// Frames so far.
    pub frames: usize,
    /// Mean weighted reward per frame.
    pub reward: f64,
    /// Mean of every unweighted term per frame.
    pub terms: [f64; 7],
    /// Episodes finished in this iteration.
    pub episodes: usize,
    /// Of which reached the goal.
    pub successes: usize,
    /// Of which terminated (crash, limits).
    pub terminated: usize,
    /// Policy loss.
    pub policy_loss: f64,
    /// Value loss.
    pub value_loss: f64,
    /// Imitation loss.
    pub bc_loss: f64,
    /// Mean action standard deviation.
    pub std: f64,
}

struct Env {
    scn: Scenario,
    env: GridEnv,
    flow: Box<FlowStage<StudentFlow>>,
    conv: DobsConvention,
    last: [f32; ACTION_LEN],
    lidar: Vec<f32>,
    state: [f32; STATE_LEN],
    seed: u64,
    episode: u64,
}

struct StepOut {
    reward: f64,
    terms: Terms,
    done: bool,
    terminal: bool,
    success: bool,
}

impl Env {
    fn new(scn: Scenario, flow: StudentFlow, seed: u64, conv: DobsConvention) -> Env {
        let env = GridEnv::new(&scn, seed, conv);
        let mut e = Env {
            scn,
            env,
            flow: Box::new(FlowStage::new(flow)),
            conv,
            last: [0.0; ACTION_LEN],
            lidar: vec![0.0; LIDAR_LEN],
            state: [0.0; STATE_LEN],
            seed,
            episode: 0,
        };
        e.observe();
        e
    }

    fn reset(&mut self) {
        self.episode += 1;
        let seed = p2m_sim::bench::trial_seed(self.seed, self.episode);
        self.env = GridEnv::new(&self.scn, seed, self.conv);
        self.flow.reset();
        self.last = [0.0; ACTION_LEN];
        self.observe();
    }

    fn observe(&mut self) {
        let fine = *self.env.fine();
        let dm = DistanceMap::from_fine(&fine);
        let p = self.env.vehicle.p.map(|x| x as f32);
        let pf = *self.flow.tick_observed(&FlowFrame::from_fine(&fine), &fine, p);
        let n = MAP_W * MAP_H;
        self.lidar[..n].copy_from_slice(dm.0.as_flattened());
        self.lidar[n..2 * n].copy_from_slice(pf.0[0].as_flattened());
        self.lidar[2 * n..3 * n].copy_from_slice(pf.0[1].as_flattened());
        self.lidar[3 * n..].copy_from_slice(pf.0[2].as_flattened());
        let f = |v: [f64; 3]| v.map(|x| x as f32);
        let (p, v, g) = (f(self.env.vehicle.p), f(self.env.vehicle.v), f(self.env.goal));
        self.state = state_input(&p, &v, &self.last, &g);
    }

    fn step(&mut self, a: [f32; ACTION_LEN], w: &Terms) -> StepOut {
        let st = self.env.step(a.map(f64::from));
        self.last = a;
        let p = self.env.vehicle.p;
        let g = self.env.goal;
        let dg = ((g[0] - p[0]).powi(2) + (g[1] - p[1]).powi(2) + (g[2] - p[2]).powi(2)).sqrt();
        let success = st.termination.is_none() && dg < self.scn.flight.goal_radius_m;
        let terminal = st.termination.is_some();
        let done = terminal || success || st.truncated;
        let out = StepOut { reward: st.terms.total(w), terms: st.terms, done, terminal, success };
        if done {
            self.reset();
        } else {
            self.observe();
        }
        out
    }
}

/// Running mean and variance (the reference's ValueNorm, beta 0.995).
struct Norm {
    mean: f64,
    sq: f64,
    debias: f64,
}

impl Norm {
    fn update(&mut self, x: &[f64]) {
        let b = 0.995;
        let m = x.iter().sum::<f64>() / x.len().max(1) as f64;
        let s = x.iter().map(|v| v * v).sum::<f64>() / x.len().max(1) as f64;
        self.mean = b * self.mean + (1.0 - b) * m;
        self.sq = b * self.sq + (1.0 - b) * s;
        self.debias = b * self.debias + (1.0 - b);
    }

    fn stats(&self) -> (f64, f64) {
        let d = self.debias.max(1e-5);
        let m = self.mean / d;
        let var = (self.sq / d - m * m).max(1e-2);
        (m, var.sqrt())
    }
}

/// Imitation data on the device, for the imitation term.
pub struct BcData {
    /// `[N, 4, 36, 6]` (the core's `Lidar`).
    pub lidar: Tensor,
    /// `[N, 9]`.
    pub state: Tensor,
    /// `[N, 3]`, m/s^2.
    pub action: Tensor,
}

/// Fine-tunes `net` with PPO; `worlds` are cycled over the environments; `log` is called
/// after every iteration.
///
/// # Errors
/// A model or optimiser problem.
#[allow(clippy::too_many_arguments)]
pub fn finetune(
    net: &PolicyNet,
    cfg: &Ppo,
    worlds: &[(Scenario, u32)],
    flow: &FlowSpec,
    seed: u64,
    bc: Option<&BcData>,
    threads: usize,
    bar: &ProgressBar,
    log: &mut dyn FnMut(&IterLog),
) -> Result<(), String> {
    let device = net.vs.device();
    crate::policy_train::check_flow(net.layout(), &StudentFlow::load(flow)?, "the flow model")?;
    let (conv, w_dobs) = cfg.dobs()?;
    let weights = Terms { dobs: w_dobs, ..WEIGHTS };
    let cycle: Vec<&Scenario> =
        worlds.iter().flat_map(|(s, w)| std::iter::repeat_n(s, *w as usize)).collect();
    let mut envs: Vec<Env> = (0..cfg.envs)
        .map(|i| {
            let s = p2m_sim::bench::trial_seed(seed ^ 0x0990_5eed, i as u64);
            StudentFlow::load(flow).map(|f| Env::new(cycle[i % cycle.len()].clone(), f, s, conv))
        })
        .collect::<Result<_, _>>()?;
    tch::no_grad(|| {
        let mut ls = net.log_std();
        let _ = ls.fill_(cfg.log_std);
    });
    let mut opt = tch::nn::Adam::default().build(&net.vs, cfg.lr).map_err(|e| e.to_string())?;
    let mut norm = Norm { mean: 0.0, sq: 0.0, debias: 0.0 };
    let (e, h) = (cfg.envs, cfg.horizon);
    let per_iter = e * h;
    let iters = cfg.frames.div_ceil(per_iter);
    let mut frames = 0usize;
    tch::manual_seed(seed as i64);
    for it in 0..iters {
        let mut obs_l = Vec::with_capacity(per_iter * LIDAR_LEN);
        let mut obs_s = Vec::with_capacity(per_iter * STATE_LEN);
        let mut acts = Vec::with_capacity(per_iter * ACTION_LEN);
        let mut logps = Vec::with_capacity(per_iter);
        let mut vals = Vec::with_capacity(per_iter);
        let mut rews = vec![0.0f64; per_iter];
        let mut dones = vec![false; per_iter];
        let mut terms_ = vec![false; per_iter];
        let mut lg = IterLog::default();
        let (vm, vs) = norm.stats();
        for t in 0..h {
            let l: Vec<f32> = envs.iter().flat_map(|x| x.lidar.iter().copied()).collect();
            let s: Vec<f32> = envs.iter().flat_map(|x| x.state.iter().copied()).collect();
            let lt = Tensor::from_slice(&l).view(LIDAR_SHAPE).to_device(device);
            let st = Tensor::from_slice(&s).view([e as i64, STATE_WIDTH]).to_device(device);
            let (a, logp, v) = tch::no_grad(|| {
                let tr = net.trunk(&lt, &st);
                let mean = net.mean(&tr);
                let std = net.log_std().exp();
                let a = &mean + Tensor::randn_like(&mean) * &std;
                let logp = gauss_logp(&a, &mean, &net.log_std());
                (a, logp, net.value(&tr) * vs + vm)
            });
            let a = Vec::<f32>::try_from(a.to_device(Device::Cpu).flatten(0, -1))
                .map_err(|e| e.to_string())?;
            let logp =
                Vec::<f32>::try_from(logp.to_device(Device::Cpu)).map_err(|e| e.to_string())?;
            let v = Vec::<f32>::try_from(v.to_device(Device::Cpu)).map_err(|e| e.to_string())?;
            obs_l.extend_from_slice(&l);
            obs_s.extend_from_slice(&s);
            acts.extend_from_slice(&a);
            // Step every environment, spread over the threads.
            let chunk = e.div_ceil(threads.max(1));
            let outs: Vec<StepOut> = std::thread::scope(|sc| {
                let hs: Vec<_> = envs
                    .chunks_mut(chunk)
                    .zip(a.chunks(chunk * ACTION_LEN))
                    .map(|(es, aa)| {
                        let w = &weights;
                        sc.spawn(move || {
                            es.iter_mut()
                                .zip(aa.chunks(ACTION_LEN))
                                .map(|(x, a)| x.step([a[0], a[1], a[2]], w))
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                hs.into_iter().flat_map(|h| h.join().unwrap_or_default()).collect()
            });
            if outs.len() != e {
                return Err("an environment worker failed".into());
            }
            for (i, o) in outs.iter().enumerate() {
                let k = t * e + i;
                rews[k] = o.reward;
                dones[k] = o.done;
                terms_[k] = o.terminal;
                logps.push(logp[i]);
                vals.push(f64::from(v[i]));
                lg.reward += o.reward;
                let tv = [
                    o.terms.v,
                    o.terms.a,
                    o.terms.j,
                    o.terms.h,
                    o.terms.goal,
                    o.terms.safety,
                    o.terms.dobs,
                ];
                for (acc, x) in lg.terms.iter_mut().zip(tv) {
                    *acc += x;
                }
                lg.episodes += usize::from(o.done);
                lg.successes += usize::from(o.success);
                lg.terminated += usize::from(o.terminal);
            }
        }
        // The value of the states after the last step.
        let l: Vec<f32> = envs.iter().flat_map(|x| x.lidar.iter().copied()).collect();
        let s: Vec<f32> = envs.iter().flat_map(|x| x.state.iter().copied()).collect();
        let last_v = tch::no_grad(|| {
            let lt = Tensor::from_slice(&l).view(LIDAR_SHAPE).to_device(device);
            let st = Tensor::from_slice(&s).view([e as i64, STATE_WIDTH]).to_device(device);
            net.value(&net.trunk(&lt, &st)) * vs + vm
        });
        let last_v =
            Vec::<f32>::try_from(last_v.to_device(Device::Cpu)).map_err(|e| e.to_string())?;
        // GAE: a termination has no future; a truncation or an arrival is bootstrapped
        // with the value of its own state (the next observation is a new episode's).
        let mut adv = vec![0.0f64; per_iter];
        let mut ret = vec![0.0f64; per_iter];
        for i in 0..e {
            let mut gae = 0.0;
            for t in (0..h).rev() {
                let k = t * e + i;
                let next_v = if t + 1 < h { vals[k + e] } else { f64::from(last_v[i]) };
                let (nv, carry) = if terms_[k] {
                    (0.0, 0.0)
                } else if dones[k] {
                    (vals[k], 0.0)
                } else {
                    (next_v, 1.0)
                };
                let delta = rews[k] + cfg.gamma * nv - vals[k];
                gae = delta + cfg.gamma * cfg.lambda * carry * gae;
                adv[k] = gae;
                ret[k] = gae + vals[k];
            }
        }
        norm.update(&ret);
        let (vm, vs) = norm.stats();
        let n = per_iter as i64;
        let mean_a = adv.iter().sum::<f64>() / n as f64;
        let std_a =
            (adv.iter().map(|x| (x - mean_a).powi(2)).sum::<f64>() / n as f64).sqrt().max(1e-8);
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let t_l = Tensor::from_slice(&obs_l).view(LIDAR_SHAPE).to_device(device);
        let t_s = Tensor::from_slice(&obs_s).view([n, STATE_WIDTH]).to_device(device);
        let t_a = Tensor::from_slice(&acts).view([n, ACTION_WIDTH]).to_device(device);
        let t_lp = Tensor::from_slice(&logps).to_device(device);
        let t_adv = Tensor::from_slice(&f32s(
            &adv.iter().map(|x| (x - mean_a) / std_a).collect::<Vec<_>>(),
        ))
        .to_device(device);
        let t_ret =
            Tensor::from_slice(&f32s(&ret.iter().map(|x| (x - vm) / vs).collect::<Vec<_>>()))
                .to_device(device);
        let t_v =
            Tensor::from_slice(&f32s(&vals.iter().map(|x| (x - vm) / vs).collect::<Vec<_>>()))
                .to_device(device);
        let mb = (n / cfg.minibatches.max(1) as i64).max(1);
        let warm = it < cfg.critic_warmup;
        let (mut pl_sum, mut vl_sum, mut bc_sum, mut count) = (0.0, 0.0, 0.0, 0.0);
        for _ in 0..cfg.epochs {
            let perm = Tensor::randperm(n, (Kind::Int64, device));
            for m in 0..cfg.minibatches.max(1) as i64 {
                let idx = perm.narrow(0, m * mb, mb.min(n - m * mb));
                let tr = net.trunk(&t_l.index_select(0, &idx), &t_s.index_select(0, &idx));
                let mean = net.mean(&tr);
                let logp = gauss_logp(&t_a.index_select(0, &idx), &mean, &net.log_std());
                let ratio = (logp - t_lp.index_select(0, &idx)).exp();
                let a = t_adv.index_select(0, &idx);
                let s1 = &ratio * &a;
                let s2 = ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip) * &a;
                let pl = -s1.minimum(&s2).mean(Kind::Float) * ACTION_LEN as f64;
                let ent = (net.log_std() + 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln()))
                    .sum(Kind::Float);
                let v = net.value(&tr);
                let v_old = t_v.index_select(0, &idx);
                let r = t_ret.index_select(0, &idx);
                let v_clip = &v_old + (&v - &v_old).clamp(-cfg.clip, cfg.clip);
                let vl = huber(&(&v - &r)).maximum(&huber(&(v_clip - &r))).mean(Kind::Float);
                let mut loss = &vl * 1.0;
                if !warm {
                    loss = loss + &pl - ent * cfg.entropy;
                }
                if let (Some(b), true) = (bc, cfg.bc_weight > 0.0) {
                    let nb = b.action.size()[0];
                    let bi = Tensor::randint(nb, [mb], (Kind::Int64, device));
                    let pred =
                        net.forward(&b.lidar.index_select(0, &bi), &b.state.index_select(0, &bi));
                    let d = (pred - b.action.index_select(0, &bi)) / f64::from(A_REF_M_S2);
                    let bl = (&d * &d).mean(Kind::Float);
                    bc_sum += f64::try_from(&bl).unwrap_or(f64::NAN);
                    loss += bl * cfg.bc_weight;
                }
                opt.backward_step_clip_norm(&loss, 5.0);
                pl_sum += f64::try_from(&pl).unwrap_or(f64::NAN);
                vl_sum += f64::try_from(&vl).unwrap_or(f64::NAN);
                count += 1.0;
            }
        }
        frames += per_iter;
        lg.frames = frames;
        lg.reward /= per_iter as f64;
        for x in &mut lg.terms {
            *x /= per_iter as f64;
        }
        lg.policy_loss = pl_sum / count;
        lg.value_loss = vl_sum / count;
        lg.bc_loss = bc_sum / count;
        lg.std = f64::try_from(net.log_std().exp().mean(Kind::Float)).unwrap_or(f64::NAN);
        bar.set_position(frames as u64);
        bar.set_message(format!("reward {:.3}", lg.reward));
        log(&lg);
    }
    Ok(())
}

/// Log-density of `a` under a diagonal Gaussian, summed over the action: `[N]`.
fn gauss_logp(a: &Tensor, mean: &Tensor, log_std: &Tensor) -> Tensor {
    let z = (a - mean) / log_std.exp();
    let c = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let per: Tensor = (&z * &z) * -0.5 - log_std - c;
    per.sum_dim_intlist(1, false, Kind::Float)
}

/// Huber loss, delta 10, elementwise.
fn huber(d: &Tensor) -> Tensor {
    let a = d.abs();
    let q = a.clamp_max(10.0);
    &q * &q * 0.5 + (a - &q) * 10.0
}
