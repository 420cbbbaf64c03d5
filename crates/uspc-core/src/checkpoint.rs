//! Full learner state <-> bytes: a safetensors file whose tensors are every network, target
//! network and Adam moment, and whose metadata holds one JSON header (`"uspc"`) with the
//! algorithm, config, problem, counters, multipliers and generator position.
//!
//! Restoring rebuilds the learner from the header and overwrites every tensor, so a restored
//! learner continues bit for bit like the one that was saved (tested). Tensor names are the
//! networks' own (`actor.l0.w`, `cost0.critics.l1.b`, ...), readable from Python's
//! `safetensors` package.

use std::collections::{BTreeMap, HashMap};

use candle_core::{Device, Tensor, Var};
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use crate::algo::cvpo::learner::CvpoLearner;
use crate::algo::cvpo::mstep::MStep;
use crate::algo::onpolicy::normalizer::ObsNormalizer;
use crate::algo::onpolicy::OnPolicyLearner;
use crate::algo::td3lag::Td3Learner;
use crate::algo::{Learner, LearnerBase, RewardCritics};
use crate::config::{Algorithm, Config};
use crate::error::{Error, Result};
use crate::lagrange::Lagrange;
use crate::nn::Mlp;
use crate::optim::Adam;
use crate::problem::ProblemSpec;
use crate::rng::RngState;
use crate::surrogate::CostHead;
use crate::tensorfile::{self, TensorFile};

/// Format tag; bumped on incompatible changes.
pub const FORMAT: &str = "uspc-learner-v1";

/// The JSON header.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Header {
    format: String,
    algorithm: Algorithm,
    config: Config,
    spec: ProblemSpec,
    updates: u64,
    /// Step count per optimizer name.
    optimizer_steps: BTreeMap<String, u64>,
    lagrange: Vec<Lagrange>,
    rng: RngState,
    /// CVPO's dual warm start and M-step multiplier state (CVPO variants only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    cvpo: Option<CvpoState>,
    /// The normaliser and CPO's last dual (on-policy learners only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    onpolicy: Option<OnPolicyState>,
}

/// The non-tensor state of an on-policy learner besides its multipliers.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct OnPolicyState {
    normalizer: ObsNormalizer,
    cpo_nu: f64,
}

/// The non-tensor state of a CVPO learner.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CvpoState {
    eta: f64,
    lambdas: Vec<f64>,
    mstep: MStep,
}

/// Serialises named tensors and a header into safetensors bytes.
fn encode(tensors: Vec<(String, Tensor)>, header: &Header) -> Result<Vec<u8>> {
    let data: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .into_iter()
        .map(|(name, t)| {
            let shape = t.dims().to_vec();
            let values: Vec<f32> = t.flatten_all()?.to_vec1()?;
            let bytes = values.iter().flat_map(|x| x.to_le_bytes()).collect();
            Ok((name, shape, bytes))
        })
        .collect::<Result<_>>()?;
    let views = data
        .iter()
        .map(|(n, s, b)| Ok((n.clone(), TensorView::new(Dtype::F32, s.clone(), b)?)))
        .collect::<Result<Vec<_>>>()?;
    let meta = HashMap::from([("uspc".to_string(), serde_json::to_string(header)?)]);
    Ok(safetensors::serialize(views, Some(meta))?)
}

/// Every parameter and optimizer tensor, plus each optimizer's step count.
fn collect_state(
    params: Vec<(String, &Var)>,
    optimizers: Vec<(String, &Adam)>,
) -> (Vec<(String, Tensor)>, BTreeMap<String, u64>) {
    let mut tensors: Vec<(String, Tensor)> = params
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().clone()))
        .collect();
    let mut steps = BTreeMap::new();
    for (name, opt) in optimizers {
        tensors.extend(opt.named_state(&name));
        steps.insert(name, opt.step_count());
    }
    (tensors, steps)
}

/// The header of checkpoint bytes, checked for the format tag.
fn read_header(bytes: &[u8]) -> Result<Header> {
    let header: Header = tensorfile::json_metadata(bytes, "uspc")?;
    if header.format != FORMAT {
        return Err(Error::Checkpoint(format!(
            "format {:?}, expected {FORMAT:?}",
            header.format
        )));
    }
    Ok(header)
}

/// The algorithm a checkpoint was saved by.
pub fn algorithm_of(bytes: &[u8]) -> Result<Algorithm> {
    Ok(read_header(bytes)?.algorithm)
}

/// One stored f32 tensor (its shape is checked by the caller).
fn get_tensor(st: &TensorFile, name: &str, device: &Device) -> Result<Tensor> {
    let view = st.tensor(name, Dtype::F32, None)?;
    let values: Vec<f32> = tensorfile::f32s(view.data()).collect();
    Ok(Tensor::from_vec(values, view.shape(), device)?)
}

/// Overwrites every named var (shapes must match) and every optimizer's state.
fn restore(
    st: &TensorFile,
    device: &Device,
    params: Vec<(String, Var)>,
    optimizers: Vec<(String, &mut Adam)>,
    steps: &BTreeMap<String, u64>,
) -> Result<()> {
    for (name, var) in params {
        let t = get_tensor(st, &name, device)?;
        if t.dims() != var.dims() {
            return Err(Error::Checkpoint(format!(
                "{name} has shape {:?}, expected {:?}",
                t.dims(),
                var.dims()
            )));
        }
        var.set(&t)?;
    }
    let get = |name: &str| get_tensor(st, name, device);
    for (name, opt) in optimizers {
        let step = *steps
            .get(&name)
            .ok_or_else(|| Error::Checkpoint(format!("missing step count of {name}")))?;
        opt.restore(&name, step, &get)?;
    }
    Ok(())
}

/// The networks and optimizers both learner families save, borrowed from one learner.
struct Parts<'a> {
    /// The actor network (a Gaussian actor's `net`).
    actor: &'a Mlp,
    /// The second actor and its name: TD3's `actor_target`, CVPO's `actor_old`.
    actor_copy: (&'static str, &'a Mlp),
    /// The twin reward critics, their targets and their Adam.
    reward: &'a RewardCritics,
    heads: &'a [CostHead],
    actor_opt: &'a Adam,
}

/// The optimizers of [`Parts`], mutable, for restoring.
struct OptimizersMut<'a> {
    actor_opt: &'a mut Adam,
    reward_opt: &'a mut Adam,
    heads: &'a mut [CostHead],
}

/// A learner whose tensors and optimizers are saved by name: what [`encode_learner`] writes
/// and [`rebuild`] overwrites.
trait Stored: Learner {
    /// Every parameter, by its saved name.
    fn named_params(&self) -> Vec<(String, &Var)>;

    /// Every optimizer, by its saved name.
    fn optimizers(&self) -> Vec<(String, &Adam)>;

    /// [`Stored::optimizers`], mutable, for restoring.
    fn optimizers_mut(&mut self) -> Vec<(String, &mut Adam)>;
}

/// A replay learner whose tensors [`Parts`] names; one implementation of the tensor and
/// optimizer names for both replay families.
trait Checkpointed: Learner {
    /// Borrows what is saved.
    fn parts(&self) -> Parts<'_>;

    /// Borrows the optimizers mutably.
    fn optimizer_parts(&mut self) -> OptimizersMut<'_>;
}

impl<L: Checkpointed> Stored for L {
    /// `actor.*`, the second actor, `reward.*`, `reward_target.*` and the cost heads as
    /// `cost{i}.*`.
    fn named_params(&self) -> Vec<(String, &Var)> {
        let p = self.parts();
        let mut v = p.actor.named_vars("actor");
        v.extend(p.actor_copy.1.named_vars(p.actor_copy.0));
        v.extend(p.reward.net.named_vars("reward"));
        v.extend(p.reward.target.named_vars("reward_target"));
        v.extend(
            p.heads
                .iter()
                .enumerate()
                .flat_map(|(i, h)| h.named_vars(&format!("cost{i}"))),
        );
        v
    }

    /// `opt.actor`, `opt.reward`, and per head `opt.cost{i}.critics` and (for `ssn`)
    /// `opt.cost{i}.ssn`.
    fn optimizers(&self) -> Vec<(String, &Adam)> {
        let p = self.parts();
        let mut v = vec![
            ("opt.actor".to_string(), p.actor_opt),
            ("opt.reward".to_string(), &p.reward.opt),
        ];
        for (i, h) in p.heads.iter().enumerate() {
            v.push((format!("opt.cost{i}.critics"), &h.critic_opt));
            if let Some(s) = &h.ssn {
                v.push((format!("opt.cost{i}.ssn"), &s.opt));
            }
        }
        v
    }

    fn optimizers_mut(&mut self) -> Vec<(String, &mut Adam)> {
        let OptimizersMut {
            actor_opt,
            reward_opt,
            heads,
        } = self.optimizer_parts();
        let mut v = vec![
            ("opt.actor".to_string(), actor_opt),
            ("opt.reward".to_string(), reward_opt),
        ];
        for (i, h) in heads.iter_mut().enumerate() {
            v.push((format!("opt.cost{i}.critics"), &mut h.critic_opt));
            if let Some(s) = h.ssn.as_mut() {
                v.push((format!("opt.cost{i}.ssn"), &mut s.opt));
            }
        }
        v
    }
}

/// Implements [`Checkpointed`] for a replay learner from the paths of its actor network and
/// of its second actor's (saved under the given name). Both families keep the rest in the
/// same fields (`reward`, `actor_opt`, `base.heads`), which a trait cannot name.
macro_rules! checkpointed {
    ($learner:ty, actor: $($actor:ident).+, $copy_name:literal: $($copy:ident).+) => {
        impl Checkpointed for $learner {
            fn parts(&self) -> Parts<'_> {
                Parts {
                    actor: &self.$($actor).+,
                    actor_copy: ($copy_name, &self.$($copy).+),
                    reward: &self.reward,
                    heads: &self.base.heads,
                    actor_opt: &self.actor_opt,
                }
            }

            fn optimizer_parts(&mut self) -> OptimizersMut<'_> {
                OptimizersMut {
                    actor_opt: &mut self.actor_opt,
                    reward_opt: &mut self.reward.opt,
                    heads: &mut self.base.heads,
                }
            }
        }
    };
}

checkpointed!(Td3Learner, actor: actor, "actor_target": actor_target);
checkpointed!(CvpoLearner, actor: actor.net, "actor_old": actor_old.net);

/// Owned handles to named vars (a `Var` clone shares its storage), so the learner can be
/// borrowed mutably for its optimizers while its vars are overwritten.
fn owned(params: Vec<(String, &Var)>) -> Vec<(String, Var)> {
    params.into_iter().map(|(n, v)| (n, v.clone())).collect()
}

/// The bytes of a learner of either family: its tensors ([`Checkpointed`]) and a header of
/// the shared fields plus the family's own (`lagrange` for TD3, `cvpo` for CVPO).
fn checkpoint_of<L: Checkpointed>(
    learner: &L,
    lagrange: Vec<Lagrange>,
    cvpo: Option<CvpoState>,
) -> Result<Vec<u8>> {
    let family = FamilyState {
        lagrange,
        cvpo,
        onpolicy: None,
    };
    encode_learner(
        learner.base(),
        learner.named_params(),
        learner.optimizers(),
        family,
    )
}

/// The header fields that belong to one family.
struct FamilyState {
    lagrange: Vec<Lagrange>,
    cvpo: Option<CvpoState>,
    onpolicy: Option<OnPolicyState>,
}

/// The bytes of any learner: its parameters and optimizers, and a header of the fields every
/// learner shares plus its family's own.
fn encode_learner(
    b: &LearnerBase,
    params: Vec<(String, &Var)>,
    optimizers: Vec<(String, &Adam)>,
    family: FamilyState,
) -> Result<Vec<u8>> {
    let (tensors, optimizer_steps) = collect_state(params, optimizers);
    let header = Header {
        format: FORMAT.into(),
        algorithm: b.algo,
        config: b.cfg.clone(),
        spec: b.spec.clone(),
        updates: b.updates,
        optimizer_steps,
        lagrange: family.lagrange,
        rng: RngState::capture(&b.rng),
        cvpo: family.cvpo,
        onpolicy: family.onpolicy,
    };
    encode(tensors, &header)
}

/// A fresh learner built by `new` from the header's algorithm, config and problem, with every
/// tensor and optimizer overwritten from `bytes`; the caller restores its family's state, then
/// [`restore_counters`].
fn rebuild<L: Stored>(
    bytes: &[u8],
    header: &Header,
    new: fn(Algorithm, Config, ProblemSpec) -> Result<L>,
) -> Result<L> {
    let st = TensorFile::parse(bytes, None)?;
    let mut learner = new(header.algorithm, header.config.clone(), header.spec.clone())?;
    let device = learner.base().device.clone();
    let params = owned(learner.named_params());
    restore(
        &st,
        &device,
        params,
        learner.optimizers_mut(),
        &header.optimizer_steps,
    )?;
    Ok(learner)
}

/// Refuses a saved multiplier list that is not one per constraint.
fn check_multiplier_count(saved: usize, base: &LearnerBase) -> Result<()> {
    if saved != base.spec.num_costs {
        return Err(Error::Checkpoint(
            "multiplier count does not match the constraints".into(),
        ));
    }
    Ok(())
}

/// The update count and generator position, the last of a restore.
fn restore_counters(base: &mut LearnerBase, header: &Header) -> Result<()> {
    base.updates = header.updates;
    base.rng = header.rng.restore()?;
    Ok(())
}

impl Td3Learner {
    /// The bytes of [`crate::algo::Learner::to_checkpoint`]: the complete learner state.
    pub(crate) fn checkpoint_bytes(&self) -> Result<Vec<u8>> {
        checkpoint_of(self, self.lagrange.clone(), None)
    }

    /// Rebuilds a TD3-family learner from its [`crate::algo::Learner::to_checkpoint`] bytes.
    pub fn from_checkpoint(bytes: &[u8]) -> Result<Self> {
        let mut header = read_header(bytes)?;
        if header.algorithm.is_cvpo() || header.algorithm.is_on_policy() {
            return Err(Error::Checkpoint(format!(
                "a {} checkpoint; use Agent::from_checkpoint",
                header.algorithm.name()
            )));
        }
        let mut learner = rebuild(bytes, &header, Td3Learner::new)?;
        check_multiplier_count(header.lagrange.len(), &learner.base)?;
        learner.lagrange = std::mem::take(&mut header.lagrange);
        restore_counters(&mut learner.base, &header)?;
        Ok(learner)
    }
}

impl CvpoLearner {
    /// The bytes of [`crate::algo::Learner::to_checkpoint`]: networks, old policy, targets,
    /// Adam moments, dual warm start, M-step multipliers, generator position, counters.
    pub(crate) fn checkpoint_bytes(&self) -> Result<Vec<u8>> {
        let state = CvpoState {
            eta: self.eta,
            lambdas: self.lambdas.clone(),
            mstep: self.mstep.clone(),
        };
        checkpoint_of(self, Vec::new(), Some(state))
    }

    /// Rebuilds a CVPO learner from its [`crate::algo::Learner::to_checkpoint`] bytes.
    pub fn from_checkpoint(bytes: &[u8]) -> Result<Self> {
        let header = read_header(bytes)?;
        let state = header
            .cvpo
            .clone()
            .ok_or_else(|| Error::Checkpoint("not a CVPO checkpoint".into()))?;
        let mut learner = rebuild(bytes, &header, CvpoLearner::new)?;
        check_multiplier_count(state.lambdas.len(), &learner.base)?;
        learner.eta = state.eta;
        learner.lambdas = state.lambdas;
        learner.mstep = state.mstep;
        restore_counters(&mut learner.base, &header)?;
        Ok(learner)
    }
}

impl Stored for OnPolicyLearner {
    /// `actor.*` (mean layers, `actor.log_std`), `reward.*`, `cost{i}.*`.
    fn named_params(&self) -> Vec<(String, &Var)> {
        let mut v = self.actor.named_vars("actor");
        v.extend(self.reward.named_vars("reward"));
        for (i, c) in self.costs.iter().enumerate() {
            v.extend(c.named_vars(&format!("cost{i}")));
        }
        v
    }

    /// `opt.actor`, `opt.reward`, `opt.cost{i}`.
    fn optimizers(&self) -> Vec<(String, &Adam)> {
        let mut v = vec![
            ("opt.actor".to_string(), &self.actor_opt),
            ("opt.reward".to_string(), &self.reward.opt),
        ];
        for (i, c) in self.costs.iter().enumerate() {
            v.push((format!("opt.cost{i}"), &c.opt));
        }
        v
    }

    fn optimizers_mut(&mut self) -> Vec<(String, &mut Adam)> {
        let mut v = vec![
            ("opt.actor".to_string(), &mut self.actor_opt),
            ("opt.reward".to_string(), &mut self.reward.opt),
        ];
        for (i, c) in self.costs.iter_mut().enumerate() {
            v.push((format!("opt.cost{i}"), &mut c.opt));
        }
        v
    }
}

impl OnPolicyLearner {
    /// The bytes of [`crate::algo::Learner::to_checkpoint`]: networks, Adam moments,
    /// normaliser, multipliers, generator position, version.
    pub(crate) fn checkpoint_bytes(&self) -> Result<Vec<u8>> {
        let family = FamilyState {
            lagrange: self.lagrange.clone(),
            cvpo: None,
            onpolicy: Some(OnPolicyState {
                normalizer: self.normalizer.clone(),
                cpo_nu: self.cpo_nu,
            }),
        };
        encode_learner(&self.base, self.named_params(), self.optimizers(), family)
    }

    /// Rebuilds an on-policy learner from its [`crate::algo::Learner::to_checkpoint`] bytes.
    pub fn from_checkpoint(bytes: &[u8]) -> Result<Self> {
        let mut header = read_header(bytes)?;
        let state = header
            .onpolicy
            .clone()
            .ok_or_else(|| Error::Checkpoint("not an on-policy checkpoint".into()))?;
        let mut learner = rebuild(bytes, &header, OnPolicyLearner::new)?;
        check_multiplier_count(header.lagrange.len(), &learner.base)?;
        learner.lagrange = std::mem::take(&mut header.lagrange);
        learner.normalizer = state.normalizer;
        learner.cpo_nu = state.cpo_nu;
        restore_counters(&mut learner.base, &header)?;
        learner.decay_lr();
        Ok(learner)
    }
}
