//! Imitation data for the policy: the privileged expert teaches the student through the
//! student's own sensors.
//!
//! Every tick of a flight, a [`Teacher`] runs both the expert (true obstacle states) and the
//! student (the real core pipeline on the emulated Mid-360's packets: distance map, the int8
//! flow network or no flow, the policy), records the student's policy input with the
//! expert's command as the label, and flies one of the two: the expert with probability
//! `beta` (drawn per segment of [`SEGMENT_TICKS`], so each flies stretches long enough to
//! matter), with optional Ornstein-Uhlenbeck noise on the expert's command so the data
//! covers recoveries (DART). `beta = 1` is behaviour cloning, `beta < 1` DAgger.
//!
//! Labels are the expert's horizontal command and, vertically, the damping of the vertical
//! velocity ([`vertical_label`]): the student has no altitude input.
//!
//! The pipeline is told what was flown ([`PolicyController::commanded`]), so the "last
//! action" input is always the command the vehicle really received.

use std::io::{Read as _, Write as _};
use std::path::Path;

use p2m_core::assoc::{AssocConfig, Associator};
use p2m_core::dims::{MAP_H, MAP_W};
use p2m_core::flow::{FlowEstimator, FlowKind, FrameStack, NoFlow, RawFlow};
use p2m_core::nn::{ACTION_LEN, OBS_C_MAX, STATE_LEN};
use p2m_core::pipeline::FLAG_POLICY_COMMAND;
use p2m_core::qflow::QFlow;
use p2m_sim::bench::par_indexed;
use p2m_sim::episode::{fly, Controller, Flight, Observation};
use p2m_sim::expert::Expert;
use p2m_sim::mapplan::{self, MapPlannerParams};
use p2m_sim::policy::PolicyController;
use p2m_sim::scenario::Scenario;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Values of one policy input's LiDAR tensor, as the core's pipeline gives it: every
/// channel of the range-flow layout (a paper-layout network reads the first three).
pub const LIDAR_LEN: usize = OBS_C_MAX * MAP_W * MAP_H;
/// Ticks per teacher/student segment (0.5 s).
pub const SEGMENT_TICKS: u32 = 25;
/// Correlation time of the expert's command noise, s.
pub const NOISE_TAU_S: f64 = 0.5;

/// Labelled policy inputs, in columns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Dataset {
    /// `[N, 4, 36, 6]` policy LiDAR inputs (distance map, elevation and azimuth flow, range
    /// change: the core's `Lidar`).
    pub lidar: Vec<f32>,
    /// `[N, 9]` state inputs.
    pub state: Vec<f32>,
    /// `[N, 3]` expert commands, m/s^2.
    pub action: Vec<f32>,
}

/// Version 2: four LiDAR channels per sample (version 1 had the paper's three).
const MAGIC: &[u8; 8] = b"P2MIMIT2";

impl Dataset {
    /// Samples held.
    pub fn len(&self) -> usize {
        self.action.len() / ACTION_LEN
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.action.is_empty()
    }

    /// Appends `other`.
    pub fn extend(&mut self, other: &Dataset) {
        self.lidar.extend_from_slice(&other.lidar);
        self.state.extend_from_slice(&other.state);
        self.action.extend_from_slice(&other.action);
    }

    /// Writes it (magic, count, then the three columns as little-endian f32).
    ///
    /// # Errors
    /// The file could not be written.
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
        f.write_all(MAGIC)?;
        f.write_all(&(self.len() as u64).to_le_bytes())?;
        for col in [&self.lidar, &self.state, &self.action] {
            for v in col {
                f.write_all(&v.to_le_bytes())?;
            }
        }
        f.flush()
    }

    /// Reads what [`Dataset::save`] wrote, checking the magic and the length.
    ///
    /// # Errors
    /// The file could not be read or is not a whole dataset.
    pub fn load(path: &Path) -> std::io::Result<Dataset> {
        let bad = |m: &str| std::io::Error::new(std::io::ErrorKind::InvalidData, m.to_string());
        let mut bytes = Vec::new();
        std::fs::File::open(path)?.read_to_end(&mut bytes)?;
        if bytes.len() < 16 || &bytes[..8] != MAGIC {
            return Err(bad("not a p2m imitation dataset"));
        }
        let n =
            u64::from_le_bytes(bytes[8..16].try_into().map_err(|_| bad("short header"))?) as usize;
        let per = LIDAR_LEN + STATE_LEN + ACTION_LEN;
        if bytes.len() != 16 + 4 * n * per {
            return Err(bad("truncated dataset"));
        }
        let mut vals =
            bytes[16..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]));
        let mut take = |k: usize| vals.by_ref().take(k).collect::<Vec<f32>>();
        Ok(Dataset {
            lidar: take(n * LIDAR_LEN),
            state: take(n * STATE_LEN),
            action: take(n * ACTION_LEN),
        })
    }
}

/// The student's flow stage: the int8 network, motion by association, or none (the
/// "without flow" ablation).
pub enum StudentFlow {
    /// The core int8 point-flow network.
    Int8(Box<QFlow>),
    /// Motion by association in space (`p2m_core::assoc`).
    Association(Box<Associator>),
    /// Flow channels zero.
    None(NoFlow),
}

/// The flow stage a training config names (`flow = "none" | "association[-rigid][-TICKS]" |
/// FILE`).
#[derive(Debug, Clone, PartialEq)]
pub enum FlowSpec {
    /// No flow (the ablation).
    None,
    /// Motion by association in space, with the config's way of forming motion
    /// ([`AssocConfig::DEFAULT`] for `association`, [`AssocConfig::RIGID`] for
    /// `association-rigid`, [`AssocConfig::named`]'s for either with an interval).
    Association(AssocConfig),
    /// An int8 flow model file's bytes.
    Model(Vec<u8>),
}

impl FlowEstimator for StudentFlow {
    fn estimate(&mut self, image0: &FrameStack<'_>, image1: &FrameStack<'_>, out: &mut RawFlow) {
        match self {
            StudentFlow::Int8(n) => n.estimate(image0, image1, out),
            StudentFlow::Association(a) => a.estimate(image0, image1, out),
            StudentFlow::None(n) => n.estimate(image0, image1, out),
        }
    }

    fn kind(&self) -> FlowKind {
        match self {
            StudentFlow::Int8(n) => n.kind(),
            StudentFlow::Association(a) => a.kind(),
            StudentFlow::None(n) => n.kind(),
        }
    }

    fn observe(&mut self, fine: &p2m_core::FineGrid, position_m: [f32; 3]) {
        match self {
            StudentFlow::Int8(n) => n.observe(fine, position_m),
            StudentFlow::Association(a) => a.observe(fine, position_m),
            StudentFlow::None(n) => n.observe(fine, position_m),
        }
    }

    fn reset(&mut self) {
        match self {
            StudentFlow::Int8(n) => FlowEstimator::reset(n.as_mut()),
            StudentFlow::Association(a) => a.reset(),
            StudentFlow::None(n) => n.reset(),
        }
    }
}

impl StudentFlow {
    /// The flow stage `spec` names.
    ///
    /// # Errors
    /// The flow model file is bad, or the association's config is out of its bounds.
    pub fn load(spec: &FlowSpec) -> Result<StudentFlow, String> {
        Ok(match spec {
            FlowSpec::Association(cfg) => StudentFlow::Association(Box::new(
                Associator::new(*cfg).ok_or("the association's config is out of its bounds")?,
            )),
            FlowSpec::Model(b) => {
                let mut n = Box::new(QFlow::ZERO);
                n.load(b).map_err(|e| format!("flow model: {e}"))?;
                StudentFlow::Int8(n)
            }
            FlowSpec::None => StudentFlow::None(NoFlow),
        })
    }
}

/// Expert and student flying together, recording the student's inputs with the expert's
/// labels.
pub struct Teacher {
    /// The expert whose commands are the labels ([`Expert::default`] unless replaced).
    pub expert: Expert,
    student: PolicyController<StudentFlow>,
    beta: f64,
    noise_m_s2: f64,
    rng: ChaCha8Rng,
    expert_flies: bool,
    noise: [f64; 3],
    tick: u32,
    /// The expert replans on every tick in continuity with the velocity flown rather than
    /// with its own last choice, so that its label is a function of the state the student
    /// sees (the first policy's recipe). Off (the default), it keeps its own plan whoever
    /// flies, replanning as when it flies alone (see [`Teacher::act`]).
    pub relabel_every_tick: bool,
    /// Teach with the map planner ([`p2m_sim::mapplan`]: the expert's planner on the
    /// student's own input, so every label is a function of that tick's input) instead of
    /// the privileged expert; the expert still flies the ticks without a complete input.
    pub map: Option<MapPlannerParams>,
    /// What the map planner labels with.
    pub map_labels: MapLabels,
    /// What it recorded.
    pub data: Dataset,
}

/// What the map planner teaching ([`Teacher::map`]) plans with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapLabels {
    /// The student's input alone ([`mapplan::plan`]).
    Input,
    /// The discs' true motion ([`mapplan::plan_knowing_motion`]).
    KnowsMotion,
    /// The student's input with each disc's motion along the line of sight from its own
    /// change-of-range channel ([`mapplan::plan_with_range`] on [`mapplan::range_channel`],
    /// as `p2m bench --controller map-expert-range` flies), so the labels stay a function
    /// of that input.
    ReadsRange,
}

impl Teacher {
    /// A teacher flying the expert with probability `beta`, the student (policy model file
    /// `policy`, flow stage `flow`) otherwise; `noise_m_s2` is the standard deviation of the
    /// noise on the expert's flown command.
    ///
    /// # Errors
    /// The student's models are bad.
    pub fn new(
        policy: &[u8],
        flow: StudentFlow,
        scn: &Scenario,
        beta: f64,
        noise_m_s2: f64,
        seed: u64,
    ) -> Result<Teacher, String> {
        let student = PolicyController::with_estimator("student", policy, &scn.lidar, flow)
            .map_err(|e| format!("student: {e}"))?;
        Ok(Teacher {
            expert: Expert::default(),
            student,
            beta,
            noise_m_s2,
            rng: ChaCha8Rng::seed_from_u64(seed),
            expert_flies: true,
            noise: [0.0; 3],
            tick: 0,
            relabel_every_tick: false,
            map: None,
            map_labels: MapLabels::Input,
            data: Dataset::default(),
        })
    }
}

impl Controller for Teacher {
    fn name(&self) -> String {
        "teacher".into()
    }

    fn needs_lidar(&self) -> bool {
        true
    }

    fn reset(&mut self) {
        self.expert.reset();
        self.student.reset();
        self.noise = [0.0; 3];
        self.tick = 0;
    }

    fn act(&mut self, obs: &Observation<'_>) -> [f64; 3] {
        // Replanned from the velocity flown on every tick, the expert is held to no choice
        // where the student flies and its labels jump more from tick to tick (1.3x the mean
        // change in a DAgger flight of the test; `examples/student_trace` shows the jumps).
        // By default it keeps its own plan (replanning every `replan_ticks` in continuity
        // with its last choice), and a teacher that only lets it fly flies its own flight.
        if self.relabel_every_tick {
            self.expert.continue_from([obs.velocity[0], obs.velocity[1]]);
        }
        let a_s = self.student.act(obs);
        let complete = self.student.last_flags() & FLAG_POLICY_COMMAND != 0;
        // The map planner labels the ticks with a complete input; the privileged expert
        // runs only on the others (before the first scan, or while an input is stale).
        let a_e = match (&self.map, complete) {
            (Some(m), true) => {
                let p = self.student.pipeline();
                let (l, s) = (p.lidar(), p.state_input());
                match self.map_labels {
                    MapLabels::Input => mapplan::plan(m, obs.vehicle, l, s),
                    MapLabels::KnowsMotion => {
                        mapplan::plan_knowing_motion(m, obs.vehicle, l, s, obs.world, obs.position)
                    }
                    MapLabels::ReadsRange => {
                        let range = mapplan::range_channel(p.flow());
                        mapplan::plan_with_range(m, obs.vehicle, l, s, &range)
                    }
                }
            }
            _ => self.expert.act(obs),
        };
        if complete {
            // The inputs were complete and fresh: a sample.
            let p = self.student.pipeline();
            self.data.lidar.extend(p.lidar().iter().flatten().flatten());
            self.data.state.extend_from_slice(p.state_input());
            let label = [a_e[0], a_e[1], vertical_label(obs.velocity[2])];
            self.data.action.extend(label.iter().map(|&x| x as f32));
        }
        if self.tick.is_multiple_of(SEGMENT_TICKS) {
            self.expert_flies = self.rng.gen_bool(self.beta.clamp(0.0, 1.0));
        }
        self.tick = self.tick.wrapping_add(1);
        let alpha = p2m_sim::episode::DT_S / NOISE_TAU_S;
        for n in &mut self.noise {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            *n += -alpha * *n + self.noise_m_s2 * (2.0 * alpha).sqrt() * z;
        }
        let flown = if self.expert_flies {
            [a_e[0] + self.noise[0], a_e[1] + self.noise[1], a_e[2] + 0.3 * self.noise[2]]
        } else {
            a_s
        };
        self.student.commanded(flown);
        flown
    }
}

pub use p2m_sim::mapplan::{VERTICAL_DAMPING_PER_S, VERTICAL_LABEL_MAX_M_S2};

/// The vertical part of a label: the expert holds its height with `4 (h - z) - 3 v_z`, but
/// the student cannot see its height (the height filter keeps the ground out of the map,
/// and the state holds no altitude, as in the reference), so it is taught the part it can
/// see: damping of the vertical velocity ([`mapplan::vertical_hold`]).
pub fn vertical_label(v_z: f64) -> f64 {
    mapplan::vertical_hold(v_z)
}

/// One flight to fly: its world and seed.
#[derive(Debug, Clone)]
pub struct Job {
    /// The world.
    pub scenario: Scenario,
    /// The trial seed.
    pub seed: u64,
}

/// Flies `jobs` on `threads` workers with teachers from `make`; returns the pooled data
/// (in job order, so it does not depend on the thread count) and the flights.
///
/// # Errors
/// A teacher could not be made.
pub fn collect(
    jobs: &[Job],
    threads: usize,
    make: &(dyn Fn(&Job) -> Result<Teacher, String> + Sync),
    progress: &(dyn Fn() + Sync),
) -> Result<(Dataset, Vec<Flight>), String> {
    let out = par_indexed(jobs.len(), threads, &|| (), &|_: &mut (), i| {
        let j = &jobs[i];
        let r = make(j).map(|mut t| {
            let f = fly(&j.scenario, j.seed, &mut t, false);
            (std::mem::take(&mut t.data), f)
        });
        progress();
        r
    });
    let mut data = Dataset::default();
    let mut flights = Vec::new();
    for r in out {
        let (d, f) = r?;
        data.extend(&d);
        flights.push(f);
    }
    Ok((data, flights))
}
