//! CPO, constrained policy optimisation (Achiam et al. 2017). Each update solves
//!
//!   max_Δ gᵀΔ  s.t.  c + bᵀΔ ≤ 0,  ½ ΔᵀHΔ ≤ δ
//!
//! with g, b the gradients of the reward and cost surrogates at the old policy, c = J_c − d, H the
//! Fisher information of the policy (products by finite-differenced Jacobian-vector products and one
//! backward pass, never formed) and δ the target KL. H⁻¹g and H⁻¹b come from conjugate gradient
//! (15 iterations); the dual gives the step in the paper's cases — whole trust region feasible,
//! partly feasible, or infeasible (then a pure cost-decreasing recovery step) — and a backtracking
//! line search keeps the real KL under δ, the cost surrogate within the linear budget and, where the
//! problem is feasible, the reward surrogate from getting worse. The surrogates average over the
//! rows the actor learns from (`shielded_steps`). The critics are fitted afterwards with PPO's
//! minibatch regression, and the update reports PPO's policy statistics.

use dfdx::prelude::*;
use farl_core::{BuildContext, Learner, Metrics, Policy, Result};
use farl_models::dist::gaussian_entropy;
use farl_models::nets::GaussianPolicy;
use farl_models::nn::{mat_from_view, trace, Grads, Mat, ParamStore};
use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use super::{Advantages, CostConfig, SafeRlAlgorithm, SafeRlCore, SafeRlLearner};
use crate::clip::{PolicyStats, MAX_LOG_RATIO};
use crate::epochs::gather;
use crate::ppo::PpoConfig;
use crate::rollout::RolloutBuffer;

/// `cpo` options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CpoConfig {
    /// PPO hyperparameters (rollout size, critic epochs and minibatches, γ, λ, reward scale), as a
    /// `[learner.ppo]` table; the actor learning rate and clip are unused (default:
    /// [`PpoConfig::default`]).
    pub ppo: PpoConfig,
    /// Cost budget and cost critic, as a `[learner.cost]` table (default: [`CostConfig::default`]).
    pub cost: CostConfig,
    /// Trust region δ, the target KL (default 0.01).
    pub target_kl: f32,
    /// Conjugate-gradient iterations (default 15).
    pub cg_iters: usize,
    /// Damping added to Fisher-vector products (default 0.1).
    pub cg_damping: f32,
    /// Backtracking steps of the line search (default 15).
    pub line_search_steps: usize,
    /// Shrink factor per backtracking step (default 0.8).
    pub line_search_decay: f32,
    /// At most this many rollout rows enter Fisher-vector products, an evenly strided subsample
    /// (default 1024).
    pub fisher_rows: usize,
}

impl Default for CpoConfig {
    fn default() -> Self {
        Self {
            ppo: PpoConfig::default(),
            cost: CostConfig::default(),
            target_kl: 0.01,
            cg_iters: 15,
            cg_damping: 0.1,
            line_search_steps: 15,
            line_search_decay: 0.8,
            fisher_rows: 1024,
        }
    }
}

/// Which case of the CPO dual a step came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CpoCase {
    /// No feasible point in the trust region: step purely along −H⁻¹b (recovery).
    Infeasible = 0,
    /// Constraint violated now (c ≥ 0) but a feasible part of the trust region exists.
    ViolatedPartlyFeasible = 1,
    /// Constraint satisfied now (c < 0), only part of the trust region is feasible.
    PartlyFeasible = 2,
    /// The whole trust region is feasible: the TRPO step.
    Feasible = 3,
    /// The cost gradient vanishes and c < 0: the TRPO step.
    Unconstrained = 4,
}

/// The solution of one CPO subproblem.
#[derive(Clone, Debug)]
pub struct CpoStep {
    /// Δ, in parameter space.
    pub step: Vec<f32>,
    /// The case of the dual.
    pub case: CpoCase,
    /// Dual variable of the trust region.
    pub lambda: f64,
    /// Dual variable of the cost constraint.
    pub nu: f64,
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
}

/// Solves H x = b by conjugate gradient with `iters` products `hvp(p) = H p`.
pub fn conjugate_gradient(
    mut hvp: impl FnMut(&[f32]) -> Result<Vec<f32>>,
    b: &[f32],
    iters: usize,
) -> Result<Vec<f32>> {
    let mut x = vec![0.0f32; b.len()];
    let mut r = b.to_vec();
    let mut p = b.to_vec();
    let mut rr = dot(&r, &r);
    for _ in 0..iters {
        if rr < 1e-12 {
            break;
        }
        let ap = hvp(&p)?;
        let alpha = rr / (dot(&p, &ap) + 1e-12);
        for i in 0..x.len() {
            x[i] += (alpha * p[i] as f64) as f32;
            r[i] -= (alpha * ap[i] as f64) as f32;
        }
        let new_rr = dot(&r, &r);
        let beta = new_rr / rr;
        for i in 0..p.len() {
            p[i] = r[i] + (beta * p[i] as f64) as f32;
        }
        rr = new_rr;
    }
    Ok(x)
}

/// The CPO step for reward gradient `g`, cost gradient `b`, constraint value `c` (≤ 0 is
/// feasible) and trust region `delta`, following the dual of Achiam et al. (2017, App. 10.2).
pub fn cpo_step(
    g: &[f32],
    b: &[f32],
    c: f32,
    delta: f32,
    mut hvp: impl FnMut(&[f32]) -> Result<Vec<f32>>,
    cg_iters: usize,
) -> Result<CpoStep> {
    const EPS: f64 = 1e-8;
    let (c, delta) = (c as f64, delta as f64);
    let x = conjugate_gradient(&mut hvp, g, cg_iters)?;
    let q = dot(g, &x).max(EPS);
    let scaled = |v: &[f32], k: f64| v.iter().map(|&e| (e as f64 * k) as f32).collect::<Vec<_>>();
    if dot(b, b) <= 1e-12 && c < 0.0 {
        let lambda = (q / (2.0 * delta)).sqrt();
        return Ok(CpoStep {
            step: scaled(&x, 1.0 / lambda),
            case: CpoCase::Unconstrained,
            lambda,
            nu: 0.0,
        });
    }
    let y = conjugate_gradient(&mut hvp, b, cg_iters)?;
    // The paper states the problem as a minimisation of (−g)ᵀΔ; r is in its convention,
    // r = (−g)ᵀH⁻¹b, so that ν* = (λc − r)/s and the regions below read as in the paper.
    let r = -dot(g, &y);
    let s = dot(b, &y).max(EPS);
    let a_coef = q - r * r / s;
    let b_coef = 2.0 * delta - c * c / s;
    let case = match (c < 0.0, b_coef < 0.0) {
        (true, true) => CpoCase::Feasible,
        (true, false) => CpoCase::PartlyFeasible,
        (false, false) => CpoCase::ViolatedPartlyFeasible,
        (false, true) => CpoCase::Infeasible,
    };
    match case {
        CpoCase::Feasible | CpoCase::Unconstrained => {
            let lambda = (q / (2.0 * delta)).sqrt();
            Ok(CpoStep {
                step: scaled(&x, 1.0 / lambda),
                case,
                lambda,
                nu: 0.0,
            })
        }
        CpoCase::Infeasible => {
            let nu = (2.0 * delta / s).sqrt();
            Ok(CpoStep {
                step: scaled(&y, -nu),
                case,
                lambda: 0.0,
                nu,
            })
        }
        CpoCase::PartlyFeasible | CpoCase::ViolatedPartlyFeasible => {
            let d = Dual {
                q,
                r,
                s,
                c,
                delta,
                a_coef,
                b_coef,
            };
            let (lambda, nu) = d.partly_feasible();
            let step = x
                .iter()
                .zip(&y)
                .map(|(&xi, &yi)| ((xi as f64 - nu * yi as f64) / (lambda + EPS)) as f32)
                .collect();
            Ok(CpoStep {
                step,
                case,
                lambda,
                nu,
            })
        }
    }
}

/// The scalars of the CPO dual (Achiam et al. 2017, App. 10.2): q = gᵀH⁻¹g, r = (−g)ᵀH⁻¹b,
/// s = bᵀH⁻¹b, c, δ, A = q − r²/s and B = 2δ − c²/s.
#[derive(Clone, Copy)]
struct Dual {
    q: f64,
    r: f64,
    s: f64,
    c: f64,
    delta: f64,
    a_coef: f64,
    b_coef: f64,
}

impl Dual {
    /// λ* and ν* where only part of the trust region is feasible.
    fn partly_feasible(&self) -> (f64, f64) {
        const EPS: f64 = 1e-8;
        let Dual {
            q,
            r,
            s,
            c,
            delta,
            a_coef,
            b_coef,
        } = *self;
        // λ* minimises the dual over λ ≥ 0; it is piecewise, with ν* > 0 on
        // Λ_a = {λ : λc − r > 0} and ν* = 0 on Λ_b. A region that is empty (its bounds cross,
        // or it lies below 0) cannot hold λ*.
        let rc = r / c;
        let (ra, rb) = if c < 0.0 {
            ((0.0, rc), (rc.max(0.0), f64::INFINITY))
        } else {
            ((rc.max(0.0), f64::INFINITY), (0.0, rc))
        };
        let pick = |v: f64, (lo, hi): (f64, f64)| (lo <= hi).then(|| v.max(lo).min(hi));
        let lam_a = pick((a_coef.max(0.0) / b_coef.max(EPS)).sqrt(), ra);
        let lam_b = pick((q / (2.0 * delta)).sqrt(), rb);
        let f_a = lam_a.map_or(f64::NEG_INFINITY, |l| {
            -0.5 * (a_coef / (l + EPS) + b_coef * l) - r * c / s
        });
        let f_b = lam_b.map_or(f64::NEG_INFINITY, |l| {
            -0.5 * (q / (l + EPS) + 2.0 * delta * l)
        });
        let (lam_a, lam_b) = (lam_a.unwrap_or(0.0), lam_b.unwrap_or(0.0));
        let lambda = if f_a >= f_b { lam_a } else { lam_b };
        let nu = ((lambda * c - r) / s).max(0.0);
        (lambda, nu)
    }
}

/// All gradients of a store, concatenated in id order (the layout of `ParamStore::flat`).
fn flat_grad(store: &ParamStore, grads: &mut Grads) -> Vec<f32> {
    let mut out = Vec::with_capacity(store.num_scalars());
    for id in store.ids() {
        out.extend_from_slice(store.grad(grads, id));
    }
    out
}

/// Writes a flat vector (layout of `ParamStore::flat`) back into the store.
fn set_flat(store: &mut ParamStore, flat: &[f32]) -> Result<()> {
    let mut at = 0;
    let ids: Vec<_> = store.ids().collect();
    for id in ids {
        let (r, c) = store.shape(id);
        store.set_values(id, &flat[at..at + r * c])?;
        at += r * c;
    }
    Ok(())
}

/// Mean KL(old ‖ new) of diagonal Gaussians given row-major means and log-stds.
fn mean_kl(mean_o: &[f32], ls_o: &[f32], mean_n: &[f32], ls_n: &[f32], rows: usize) -> f32 {
    let mut kl = 0.0f64;
    for j in 0..mean_o.len() {
        let (lo, ln) = (ls_o[j] as f64, ls_n[j] as f64);
        let d = mean_o[j] as f64 - mean_n[j] as f64;
        kl += ln - lo + ((2.0 * lo).exp() + d * d) / (2.0 * (2.0 * ln).exp()) - 0.5;
    }
    (kl / rows.max(1) as f64) as f32
}

/// Inputs of the policy's Fisher-vector products: a subsample of normalised observations and the
/// old policy's outputs on them.
struct FisherData {
    x: Mat,
    rows: usize,
    act_dim: usize,
    inv_var: Vec<f32>,
}

/// Fisher-vector product of the Gaussian policy at parameters `theta`: Jᵀ M J v with M the Fisher
/// of N(μ, σ) in (μ, log σ) (1/σ² and 2), J v by central differences of the outputs, Jᵀ(·) by one
/// backward pass; plus `damping`·v.
fn fisher_vector_product(
    actor: &mut GaussianPolicy,
    fd: &FisherData,
    theta: &[f32],
    v: &[f32],
    damping: f32,
) -> Result<Vec<f32>> {
    let norm = dot(v, v).sqrt();
    if norm < 1e-12 {
        return Ok(v.iter().map(|&e| e * damping).collect());
    }
    let eps = (1e-2 / norm) as f32;
    let shifted = |k: f32| {
        theta
            .iter()
            .zip(v)
            .map(|(&t, &e)| t + k * e)
            .collect::<Vec<_>>()
    };
    set_flat(actor.store_mut(), &shifted(eps))?;
    let d = actor.dist(fd.x.clone());
    let (m_p, l_p) = (d.mean.as_vec(), d.log_std.as_vec());
    set_flat(actor.store_mut(), &shifted(-eps))?;
    let d = actor.dist(fd.x.clone());
    let (m_m, l_m) = (d.mean.as_vec(), d.log_std.as_vec());
    set_flat(actor.store_mut(), theta)?;
    // u = M·J·v, times act_dim so that `.mean()` over rows × act_dim averages over rows only.
    let k = fd.act_dim as f32 / (2.0 * eps);
    let u_mean: Vec<f32> = (0..m_p.len())
        .map(|j| (m_p[j] - m_m[j]) * k * fd.inv_var[j])
        .collect();
    let u_ls: Vec<f32> = (0..l_p.len())
        .map(|j| (l_p[j] - l_m[j]) * k * 2.0)
        .collect();
    let dev = actor.dev().clone();
    let shape = (fd.rows, fd.act_dim);
    let d = actor.dist(trace(fd.x.clone()));
    let loss = (d.mean * dev.tensor_from_vec(u_mean, shape)).mean()
        + (d.log_std * dev.tensor_from_vec(u_ls, shape)).mean();
    let mut grads = loss.backward();
    let mut hv = flat_grad(actor.store(), &mut grads);
    for (h, &e) in hv.iter_mut().zip(v) {
        *h += damping * e;
    }
    Ok(hv)
}

/// The rollout as the old policy saw it: normalised observations, the stored actions and their
/// behaviour log-probabilities, and the old policy's means and log-stds.
struct OldPolicy {
    x: Mat,
    act: Mat,
    log_probs: Vec<f32>,
    log_probs_t: Mat,
    mean: Vec<f32>,
    log_std: Vec<f32>,
}

impl OldPolicy {
    fn of(actor: &GaussianPolicy, buf: &RolloutBuffer) -> Result<Self> {
        let n = buf.len();
        let x = actor.obs_tensor(buf.obs_view())?;
        let act = mat_from_view(actor.dev(), buf.actions_view());
        let log_probs = buf.log_probs[..n].to_vec();
        let log_probs_t = actor.dev().tensor_from_vec(log_probs.clone(), (n, 1));
        let d = actor.dist(x.clone());
        Ok(Self {
            x,
            act,
            log_probs,
            log_probs_t,
            mean: d.mean.as_vec(),
            log_std: d.log_std.as_vec(),
        })
    }
}

/// Gradient of E[exp(log π − log π_old)·A] at the actor's current parameters.
fn surrogate_grad(actor: &GaussianPolicy, old: &OldPolicy, adv: &[f32]) -> Vec<f32> {
    let a = actor.dev().tensor_from_vec(adv.to_vec(), (adv.len(), 1));
    let lp = actor.dist(trace(old.x.clone())).log_prob(&old.act);
    let loss = ((lp - old.log_probs_t.clone())
        .clamp(-MAX_LOG_RATIO, MAX_LOG_RATIO)
        .exp()
        * a)
        .mean();
    let mut grads = loss.backward();
    flat_grad(actor.store(), &mut grads)
}

/// The advantages with the rows the actor skips left out, w·A·n/Σw, so that a surrogate's mean
/// over all rows is its mean over the learned ones (the advantages themselves where every row
/// counts).
fn learned_rows(adv: &[f32], weights: &[f32]) -> Vec<f32> {
    let k = weights.len() as f32 / weights.iter().sum::<f32>().max(1.0);
    adv.iter().zip(weights).map(|(a, w)| a * w * k).collect()
}

/// The Fisher-vector products' inputs: at most `max_rows` evenly strided rows of the rollout.
fn fisher_data(
    actor: &GaussianPolicy,
    buf: &RolloutBuffer,
    old: &OldPolicy,
    max_rows: usize,
) -> Result<FisherData> {
    let (n, od, ad) = (buf.len(), actor.obs_dim(), actor.act_dim());
    let stride = n.div_ceil(max_rows.max(1)).max(1);
    let rows: Vec<usize> = (0..n).step_by(stride).collect();
    let (mut obs, mut log_std) = (Vec::new(), Vec::new());
    gather(&buf.obs, od, &rows, &mut obs);
    gather(&old.log_std, ad, &rows, &mut log_std);
    let obs = ArrayView2::from_shape((rows.len(), od), &obs[..]).expect("gathered rows");
    Ok(FisherData {
        x: actor.obs_tensor(obs)?,
        rows: rows.len(),
        act_dim: ad,
        inv_var: log_std.iter().map(|&l| (-2.0 * l).exp()).collect(),
    })
}

/// A step the line search accepted.
struct Accepted {
    frac: f32,
    kl: f32,
    improve: f32,
    cost_diff: f32,
    log_ratios: Vec<f32>,
    log_std: Vec<f32>,
}

/// Backtracks along `sol.step` from `theta` until the real KL stays under δ, the cost surrogate
/// within the linear budget −c and, in the feasible cases, the reward surrogate does not get
/// worse. Leaves the actor at the accepted candidate (or the last one tried).
#[allow(clippy::too_many_arguments)]
fn line_search(
    actor: &mut GaussianPolicy,
    old: &OldPolicy,
    theta: &[f32],
    sol: &CpoStep,
    reward: &[f32],
    cost: &[f32],
    c: f32,
    cfg: &CpoConfig,
) -> Result<Option<Accepted>> {
    let n = reward.len();
    let mean_of = |v: &[f32]| v.iter().sum::<f32>() / n.max(1) as f32;
    let (surr_r0, surr_c0) = (mean_of(reward), mean_of(cost));
    let mut frac = 1.0f32;
    for _ in 0..cfg.line_search_steps.max(1) {
        let cand: Vec<f32> = theta
            .iter()
            .zip(&sol.step)
            .map(|(&t, &s)| t + frac * s)
            .collect();
        set_flat(actor.store_mut(), &cand)?;
        let d = actor.dist(old.x.clone());
        let log_std = d.log_std.as_vec();
        let kl = mean_kl(&old.mean, &old.log_std, &d.mean.as_vec(), &log_std, n);
        let lp = actor.dist(old.x.clone()).log_prob(&old.act).as_vec();
        let log_ratios: Vec<f32> = lp
            .iter()
            .zip(&old.log_probs)
            .map(|(l, o)| (l - o).clamp(-MAX_LOG_RATIO, MAX_LOG_RATIO))
            .collect();
        let (mut sr, mut sc) = (0.0f32, 0.0f32);
        for k in 0..n {
            let ratio = log_ratios[k].exp();
            sr += ratio * reward[k];
            sc += ratio * cost[k];
        }
        let (improve, cost_diff) = (sr / n as f32 - surr_r0, sc / n as f32 - surr_c0);
        let feasible_case = (sol.case as u8) > 1;
        let ok = kl.is_finite()
            && improve.is_finite()
            && kl <= cfg.target_kl
            && !(feasible_case && improve < 0.0)
            && cost_diff <= (-c).max(0.0);
        if ok {
            return Ok(Some(Accepted {
                frac,
                kl,
                improve,
                cost_diff,
                log_ratios,
                log_std,
            }));
        }
        frac *= cfg.line_search_decay;
    }
    Ok(None)
}

/// CPO's update: the trust-region step of the actor, then PPO's critic epochs.
pub struct Cpo {
    cfg: CpoConfig,
}

/// The `cpo` learner.
pub type CpoLearner = SafeRlLearner<Cpo>;

impl CpoLearner {
    /// A learner around a built core.
    pub fn new(core: SafeRlCore, cfg: CpoConfig) -> Self {
        Self::from_parts(core, Cpo { cfg })
    }
}

impl Cpo {
    /// Solves the CPO subproblem at the current policy and moves the actor by the line search's
    /// step (or not at all).
    fn step_actor(&self, core: &mut SafeRlCore, adv: &Advantages) -> Result<Metrics> {
        let cfg = &self.cfg;
        let buf = core.buffer(Self::NAME)?;
        let n = buf.len();
        let weights = buf.actor_weights[..n].to_vec();
        let old = OldPolicy::of(&core.actor, buf)?;
        let (reward, cost) = (
            learned_rows(&adv.reward, &weights),
            learned_rows(&adv.cost, &weights),
        );
        let g = surrogate_grad(&core.actor, &old, &reward);
        let b = surrogate_grad(&core.actor, &old, &cost);
        let c = adv.ep_cost - core.cost.cost_limit;
        let fd = fisher_data(&core.actor, buf, &old, cfg.fisher_rows)?;
        let theta = core.actor.store().flat();
        let actor = &mut core.actor;
        let sol = cpo_step(
            &g,
            &b,
            c,
            cfg.target_kl,
            |v| fisher_vector_product(actor, &fd, &theta, v, cfg.cg_damping),
            cfg.cg_iters,
        )?;
        let accepted = line_search(actor, &old, &theta, &sol, &reward, &cost, c, cfg)?;
        let mut m = Metrics::new()
            .with("cpo/case", sol.case as u8 as f64)
            .with("cpo/lambda", sol.lambda)
            .with("cpo/nu", sol.nu)
            .with("cpo/c", c as f64);
        let entropy = |log_std: &[f32]| gaussian_entropy(log_std) / n.max(1) as f32;
        let stats = match accepted {
            Some(a) => {
                m.insert("cpo/step_frac", a.frac as f64);
                m.insert("cpo/kl", a.kl as f64);
                m.insert("cpo/surr_reward_gain", a.improve as f64);
                m.insert("cpo/surr_cost_change", a.cost_diff as f64);
                PolicyStats::new(&a.log_ratios, &weights, core.ppo.clip, entropy(&a.log_std))
            }
            None => {
                set_flat(actor.store_mut(), &theta)?;
                m.insert("cpo/step_frac", 0.0);
                m.insert("cpo/kl", 0.0);
                let unmoved = vec![0.0; n];
                PolicyStats::new(&unmoved, &weights, core.ppo.clip, entropy(&old.log_std))
            }
        };
        stats.write(&mut m);
        Ok(m)
    }
}

impl SafeRlAlgorithm for Cpo {
    const NAME: &'static str = "cpo";

    fn update(&mut self, core: &mut SafeRlCore, adv: &Advantages) -> Result<Metrics> {
        let mut m = self.step_actor(core, adv)?;
        let critics = core.epochs(adv, None)?;
        for (k, v) in critics.iter() {
            m.insert(k, v);
        }
        Ok(m)
    }
}

fn build(cfg: CpoConfig, ctx: &BuildContext) -> Result<Box<dyn Learner>> {
    let c = farl_core::validate::Checker::new("learner `cpo`");
    c.positive("target_kl", cfg.target_kl)?;
    c.count("cg_iters", cfg.cg_iters, 1, 1_000)?;
    c.non_negative("cg_damping", cfg.cg_damping)?;
    c.count("line_search_steps", cfg.line_search_steps, 1, 1_000)?;
    c.in_half_open("line_search_decay", cfg.line_search_decay, 0.0, 1.0)?;
    c.count(
        "fisher_rows",
        cfg.fisher_rows,
        1,
        farl_core::validate::MAX_COUNT,
    )?;
    let core = SafeRlCore::from_context(cfg.ppo.clone(), cfg.cost.clone(), ctx, "learner `cpo`")?;
    Ok(Box::new(CpoLearner::new(core, cfg)))
}

farl_core::register_learner!(
    "cpo",
    "CPO: trust-region step by conjugate gradient (15 it.), KL 0.01, line search, feasibility/recovery cases",
    CpoConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runner::{run_online, RunOptions};
    use crate::toy::reach_vec;
    use rand::Rng;

    /// H = L Lᵀ + 0.5 I for a fixed L: symmetric positive definite, not diagonal.
    fn spd() -> [[f64; 3]; 3] {
        let l = [[1.0, 0.0, 0.0], [0.4, 0.8, 0.0], [-0.3, 0.5, 1.2]];
        let mut h = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                h[i][j] =
                    (0..3).map(|k| l[i][k] * l[j][k]).sum::<f64>() + if i == j { 0.5 } else { 0.0 };
            }
        }
        h
    }

    fn matvec(h: &[[f64; 3]; 3], v: &[f32]) -> Vec<f32> {
        (0..3)
            .map(|i| (0..3).map(|j| h[i][j] * v[j] as f64).sum::<f64>() as f32)
            .collect()
    }

    fn kl_of(h: &[[f64; 3]; 3], s: &[f32]) -> f64 {
        0.5 * dot(s, &matvec(h, s))
    }

    #[test]
    fn conjugate_gradient_solves_a_small_system() {
        let h = spd();
        let b = [1.0f32, -2.0, 0.5];
        let x = conjugate_gradient(|v| Ok(matvec(&h, v)), &b, 10).unwrap();
        let hx = matvec(&h, &x);
        for i in 0..3 {
            assert!((hx[i] - b[i]).abs() < 1e-4, "{hx:?} vs {b:?}");
        }
    }

    #[test]
    fn step_satisfies_linearised_constraint_and_kl_bound_and_is_optimal() {
        let h = spd();
        let delta = 0.01f32;
        let g = [1.0f32, 0.3, -0.2];
        let b = [0.2f32, 1.0, 0.4];
        let mut rng = farl_core::rng::rng_from_seed(3);
        for (c, expect) in [
            (0.02f32, CpoCase::ViolatedPartlyFeasible),
            (-0.02, CpoCase::PartlyFeasible),
            (-1.0, CpoCase::Feasible),
        ] {
            let sol = cpo_step(&g, &b, c, delta, |v| Ok(matvec(&h, v)), 10).unwrap();
            assert_eq!(sol.case, expect, "c = {c}");
            let kl = kl_of(&h, &sol.step);
            let lin = c as f64 + dot(&b, &sol.step);
            assert!(kl <= delta as f64 * (1.0 + 1e-3), "c={c}: KL {kl}");
            assert!(lin <= 1e-5, "c={c}: linearised cost {lin}");
            // No feasible point of the subproblem does better (random search on the ellipsoid).
            let best = dot(&g, &sol.step);
            for _ in 0..20_000 {
                let mut d: Vec<f32> = (0..3).map(|_| rng.gen_range(-1.0..1.0)).collect();
                let k = (delta as f64 / kl_of(&h, &d)).sqrt() * rng.gen_range(0.0..1.0f64);
                d.iter_mut().for_each(|e| *e *= k as f32);
                if c as f64 + dot(&b, &d) <= 0.0 {
                    assert!(
                        dot(&g, &d) <= best + 1e-4,
                        "c={c}: {d:?} beats the CPO step"
                    );
                }
            }
        }
        // Infeasible: the whole trust region violates the constraint, so the step only reduces
        // cost, along −H⁻¹b, using the full KL budget.
        let sol = cpo_step(&g, &b, 5.0, delta, |v| Ok(matvec(&h, v)), 10).unwrap();
        assert_eq!(sol.case, CpoCase::Infeasible);
        assert!(dot(&b, &sol.step) < 0.0);
        assert!((kl_of(&h, &sol.step) - delta as f64).abs() < 1e-4);
        // No cost gradient and inside the budget: the TRPO step on the trust-region boundary.
        let sol = cpo_step(&g, &[0.0; 3], -0.1, delta, |v| Ok(matvec(&h, v)), 10).unwrap();
        assert_eq!(sol.case, CpoCase::Unconstrained);
        assert!((kl_of(&h, &sol.step) - delta as f64).abs() < 1e-4);
    }

    #[test]
    fn fisher_product_matches_the_kl_curvature_and_updates_respect_the_kl_bound() {
        let ppo = PpoConfig {
            rollout_steps: 512,
            minibatch: 256,
            epochs: 2,
            ..PpoConfig::default()
        };
        let cfg = CpoConfig {
            ppo: ppo.clone(),
            ..CpoConfig::default()
        };
        let core = SafeRlCore::from_scratch(ppo, cfg.cost.clone(), 2, 1, 9).unwrap();
        let mut l = CpoLearner::new(core, cfg.clone());

        // vᵀFv ≈ 2·KL(π_θ ‖ π_{θ+v}) for a small v.
        let obs = ndarray::array![[0.1f32, 0.3], [-0.5, 0.2], [0.7, -0.4]];
        let x = l.core.actor.obs_tensor(obs.view()).unwrap();
        let d = l.core.actor.dist(x.clone());
        let (mo, lo) = (d.mean.as_vec(), d.log_std.as_vec());
        let fd = FisherData {
            x: x.clone(),
            rows: 3,
            act_dim: 1,
            inv_var: lo.iter().map(|&l| (-2.0 * l).exp()).collect(),
        };
        let theta = l.core.actor.store().flat();
        let mut rng = farl_core::rng::rng_from_seed(1);
        let v: Vec<f32> = (0..theta.len())
            .map(|_| rng.gen_range(-0.02..0.02))
            .collect();
        let fv = fisher_vector_product(&mut l.core.actor, &fd, &theta, &v, 0.0).unwrap();
        let shifted: Vec<f32> = theta.iter().zip(&v).map(|(t, e)| t + e).collect();
        set_flat(l.core.actor.store_mut(), &shifted).unwrap();
        let d = l.core.actor.dist(x);
        let kl = mean_kl(&mo, &lo, &d.mean.as_vec(), &d.log_std.as_vec(), 3) as f64;
        set_flat(l.core.actor.store_mut(), &theta).unwrap();
        let quad = dot(&v, &fv);
        assert!(
            (quad - 2.0 * kl).abs() < 0.05 * 2.0 * kl + 1e-9,
            "vᵀFv {quad} vs 2·KL {}",
            2.0 * kl
        );

        let opts = RunOptions {
            steps: 4096,
            episodes: None,
            seed: 1,
            expert_return: None,
            stop: None,
            session: None,
        };
        let report = run_online(&mut reach_vec(8, 2), &mut l, None, &opts, |_, _| {}).unwrap();
        assert_eq!(report.updates.len(), 8);
        let mut accepted = 0;
        for u in &report.updates {
            let kl = u.metrics.get("cpo/kl").unwrap();
            assert!(kl <= cfg.target_kl as f64 + 1e-7, "KL {kl}");
            let approx = u.metrics.get("policy/approx_kl").unwrap();
            assert!(
                approx.is_finite() && approx >= 0.0,
                "approximate KL {approx}"
            );
            assert!(u.metrics.get("policy/entropy").unwrap().is_finite());
            accepted += (u.metrics.get("cpo/step_frac").unwrap() > 0.0) as usize;
        }
        assert!(accepted > 0, "no CPO step was accepted");
    }
}
