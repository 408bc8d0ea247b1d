//! `report.md`: the paper's three tables (Experiments section) from a [`Results`], plus a table of
//! every method per task. A method or task without runs shows "—" instead of breaking the report,
//! so a partial sweep already gives a readable report.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::results::{percent_reduction, MethodResults, PretrainQuality, Results, Stats};
use super::{method_label, task_label, METHODS, TASKS};

/// File name of the report inside a bench folder.
pub const REPORT_FILE: &str = "report.md";

/// What a missing cell shows.
pub const MISSING: &str = "—";

/// Tasks of `res` in FailureBench order, then any others by name.
pub fn task_order(res: &Results) -> Vec<&str> {
    let mut out: Vec<&str> = TASKS
        .iter()
        .map(|(t, _)| *t)
        .filter(|t| res.tasks.contains_key(*t))
        .collect();
    out.extend(
        res.tasks
            .keys()
            .map(String::as_str)
            .filter(|t| !TASKS.iter().any(|(n, _)| n == t)),
    );
    out
}

/// Methods present anywhere in `res`, in the paper's order, then any others by name.
pub fn method_order(res: &Results) -> Vec<&str> {
    let present = |m: &str| res.tasks.values().any(|t| t.methods.contains_key(m));
    let mut out: Vec<&str> = METHODS
        .iter()
        .map(|(m, _)| *m)
        .filter(|m| present(m))
        .collect();
    let mut others: Vec<&str> = res
        .tasks
        .values()
        .flat_map(|t| t.methods.keys().map(String::as_str))
        .filter(|m| !METHODS.iter().any(|(n, _)| n == m))
        .collect();
    others.sort_unstable();
    others.dedup();
    out.extend(others);
    out
}

fn pm(s: Option<Stats>) -> String {
    s.map_or(MISSING.to_string(), |s| {
        format!("{:.2} ± {:.2}", s.mean, s.std)
    })
}

fn bold_if(text: String, yes: bool) -> String {
    if yes && text != MISSING {
        format!("**{text}**")
    } else {
        text
    }
}

/// Index of the best mean among `means` (None entries ignored); `None` when fewer than two values
/// exist or the best is tied, since bold then says nothing.
fn best(means: &[Option<f64>], lower_is_better: bool) -> Option<usize> {
    let vals: Vec<(usize, f64)> = means
        .iter()
        .enumerate()
        .filter_map(|(i, m)| m.map(|m| (i, m)))
        .collect();
    if vals.len() < 2 {
        return None;
    }
    let key = |v: f64| if lower_is_better { v } else { -v };
    let (bi, bv) = vals
        .iter()
        .copied()
        .min_by(|a, b| key(a.1).total_cmp(&key(b.1)))?;
    let ties = vals.iter().filter(|(_, v)| *v == bv).count();
    (ties == 1).then_some(bi)
}

/// Table 1 of the paper's Fig. "failure comparison": failure episodes of FARL vs Uni-O4 per task,
/// with the % reduction and its average over the tasks where both ran.
pub fn failure_table(res: &Results) -> String {
    let mut s = String::new();
    s.push_str(
        "| Task | Uni-O4 | FARL | Reduction | FARL / Uni-O4 (95% CI) |\n|---|---:|---:|---:|---:|\n",
    );
    let mut reductions = Vec::new();
    for task in task_order(res) {
        let uni = res
            .get(task, "uni-o4")
            .and_then(MethodResults::failure_stats);
        let farl = res.get(task, "farl").and_then(MethodResults::failure_stats);
        let red = match (uni, farl) {
            (Some(u), Some(f)) => percent_reduction(u.mean, f.mean),
            _ => None,
        };
        if let Some(r) = red {
            reductions.push(r);
        }
        let b = best(&[uni.map(|s| s.mean), farl.map(|s| s.mean)], true);
        let ratio = farl
            .zip(uni)
            .and_then(|(f, u)| f.ratio_ci95(&u))
            .map_or(MISSING.to_string(), |[r, lo, hi]| {
                format!("{r:.2}× [{lo:.2}, {hi:.2}]")
            });
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {ratio} |",
            task_label(task),
            bold_if(pm(uni), b == Some(0)),
            bold_if(pm(farl), b == Some(1)),
            red.map_or(MISSING.to_string(), |r| format!("{r:.1}%")),
        );
    }
    let avg = Stats::of(&reductions).map_or(MISSING.to_string(), |a| format!("{:.1}%", a.mean));
    let _ = writeln!(s, "| **Average** | | | **{avg}** | |");
    s
}

/// The paper's Table "safe-RL comparison": final return (mean ± std over seeds) of FARL and the
/// safe-RL baselines fine-tuning the same pre-trained policy; methods as rows, tasks as columns.
pub fn safe_rl_table(res: &Results) -> String {
    let tasks = task_order(res);
    let methods = ["farl", "ppo-lag", "p3o", "cpo"];
    let mut s = String::from("| Method |");
    for t in &tasks {
        let _ = write!(s, " {} |", task_label(t));
    }
    s.push_str("\n|---|");
    s.push_str(&"---:|".repeat(tasks.len()));
    s.push('\n');
    let best_per_task: Vec<Option<usize>> = tasks
        .iter()
        .map(|t| {
            let means: Vec<Option<f64>> = methods
                .iter()
                .map(|m| {
                    res.get(t, m)
                        .and_then(MethodResults::final_return_stats)
                        .map(|s| s.mean)
                })
                .collect();
            best(&means, false)
        })
        .collect();
    for (mi, m) in methods.iter().enumerate() {
        let _ = write!(s, "| {} |", method_label(m));
        for (ti, t) in tasks.iter().enumerate() {
            let cell = pm(res.get(t, m).and_then(MethodResults::final_return_stats));
            let _ = write!(s, " {} |", bold_if(cell, best_per_task[ti] == Some(mi)));
        }
        s.push('\n');
    }
    s
}

/// The paper's Table "ablation": failure episodes of FARL vs the Recovery-RL critic (Rec-RL) and
/// MPPI recovery variants, tasks as rows.
pub fn ablation_table(res: &Results) -> String {
    let methods = ["farl", "rec-rl", "mppi"];
    let mut s =
        String::from("| Failure episodes ↓ | FARL | Rec-RL | MPPI |\n|---|---:|---:|---:|\n");
    for task in task_order(res) {
        let stats: Vec<Option<Stats>> = methods
            .iter()
            .map(|m| res.get(task, m).and_then(MethodResults::failure_stats))
            .collect();
        let b = best(
            &stats.iter().map(|s| s.map(|s| s.mean)).collect::<Vec<_>>(),
            true,
        );
        let _ = write!(s, "| {} |", task_label(task));
        for (i, st) in stats.into_iter().enumerate() {
            let _ = write!(s, " {} |", bold_if(pm(st), b == Some(i)));
        }
        s.push('\n');
    }
    s
}

/// Real-env interaction each task's pre-training spent outside fine-tuning (the task-policy
/// hand-over's tie-break), over every run of the task: one value where the runs share one
/// pre-training, mean ± std where they do not.
pub fn pretrain_interaction_table(res: &Results) -> String {
    let mut s =
        String::from("| Task | Episodes | Env steps | Failure episodes |\n|---|---:|---:|---:|\n");
    let show = |vals: Vec<f64>| {
        Stats::of(&vals).map_or(MISSING.to_string(), |st| {
            if st.std == 0.0 {
                format!("{:.0}", st.mean)
            } else {
                format!("{:.1} ± {:.1}", st.mean, st.std)
            }
        })
    };
    for task in task_order(res) {
        let spent: Vec<_> = res.tasks[task]
            .methods
            .values()
            .flat_map(|m| m.pretrain_interaction.iter())
            .collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} |",
            task_label(task),
            show(spent.iter().map(|i| i.episodes as f64).collect()),
            show(spent.iter().map(|i| i.steps as f64).collect()),
            show(spent.iter().map(|i| i.failure_episodes as f64).collect()),
        );
    }
    s
}

/// Per task, what its pre-training achieved offline (the run files' `pretrain_quality`): one row
/// of values where all its runs share one pre-training, mean ± std over the distinct ones
/// otherwise.
pub fn pretrain_quality_table(res: &Results) -> String {
    let mut s = String::from(
        "| Task | Demos | Pre-trained policy | C_H ROC-AUC, held out (95% CI) | on fresh failures (95% CI) | ε_safe | TPR at ε_safe |\n\
         |---|---:|---:|---:|---:|---:|---:|\n",
    );
    for task in task_order(res) {
        let mut distinct: Vec<&PretrainQuality> = Vec::new();
        for q in res.tasks[task]
            .methods
            .values()
            .flat_map(|m| m.pretrain_quality.iter())
        {
            if !distinct.contains(&q) {
                distinct.push(q);
            }
        }
        if distinct.is_empty() {
            continue;
        }
        let show = |f: &dyn Fn(&PretrainQuality) -> Option<f64>, digits: usize| {
            let vals: Vec<f64> = distinct.iter().filter_map(|q| f(q)).collect();
            Stats::of(&vals).map_or(MISSING.to_string(), |st| {
                if st.std == 0.0 {
                    format!("{:.digits$}", st.mean)
                } else {
                    format!("{:.digits$} ± {:.digits$}", st.mean, st.std)
                }
            })
        };
        let with_interval =
            |auc: fn(&PretrainQuality) -> Option<f64>,
             ci: fn(&PretrainQuality) -> Option<[f64; 2]>| {
                match distinct.as_slice() {
                    [q] => match (auc(q), ci(q)) {
                        (Some(a), Some([lo, hi])) => format!("{a:.3} ({lo:.3}–{hi:.3})"),
                        (Some(a), None) => format!("{a:.3}"),
                        _ => MISSING.to_string(),
                    },
                    _ => show(&|q| auc(q), 3),
                }
            };
        let auc = with_interval(|q| q.critic_roc_auc, |q| q.critic_roc_auc_ci95);
        let fresh = with_interval(|q| q.critic_fresh_roc_auc, |q| q.critic_fresh_roc_auc_ci95);
        let _ = writeln!(
            s,
            "| {} | {} | {} | {auc} | {fresh} | {} | {} |",
            task_label(task),
            show(&|q| Some(q.demo_normalized_return), 1),
            show(&|q| Some(q.policy_normalized_return), 1),
            show(&|q| Some(q.epsilon_safe), 4),
            show(&|q| Some(q.critic_tpr), 2),
        );
    }
    s
}

/// A mean with its 95% interval, `m [lo, hi]`, or the mean alone for one value.
fn with_ci(s: Option<Stats>) -> String {
    s.map_or(MISSING.to_string(), |s| match s.n {
        1 => format!("{:+.1}", s.mean),
        _ => format!(
            "{:+.1} [{:+.1}, {:+.1}]",
            s.mean,
            s.mean - s.ci95(),
            s.mean + s.ci95()
        ),
    })
}

/// Did fine-tuning improve the policy? Per task and method: the mean-action evaluation return
/// before and after (normalised, mean over seeds), their paired difference with its 95%
/// interval over seeds, and the training episodes' return (sampled actions) at the start and
/// the end of the run.
pub fn improvement_table(res: &Results) -> String {
    let mut s = String::from(
        "| Task | Method | Seeds | Before | After | After − before (95% CI) | Training return, first → last |\n\
         |---|---|---:|---:|---:|---:|---:|\n",
    );
    let mean = |x: Option<Stats>| x.map_or(MISSING.to_string(), |x| format!("{:.1}", x.mean));
    for task in task_order(res) {
        for m in method_order(res) {
            let Some(r) = res.get(task, m) else { continue };
            let [first, last] = r.training_return_stats();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} → {} |",
                task_label(task),
                method_label(m),
                r.seeds.len(),
                mean(r.initial_normalized_stats()),
                mean(r.normalized_stats()),
                with_ci(r.improvement_stats()),
                mean(first),
                mean(last),
            );
        }
    }
    s
}

/// Failure episodes per seed by the kind of their first failure, most frequent first (ties by
/// name): `boundary 12.0, off_table 0.5`; "—" without any.
pub fn failures_by_kind_cell(r: &MethodResults) -> String {
    let mut kinds: Vec<_> = r.failures_by_kind_mean().into_iter().collect();
    if kinds.is_empty() {
        return MISSING.to_string();
    }
    kinds.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    kinds
        .iter()
        .map(|(k, n)| format!("{k} {n:.1}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Every method of every task side by side: what `farl run` prints at the end.
pub fn comparison_table(res: &Results) -> String {
    let mut s = String::from(
        "| Task | Method | Seeds | Failure episodes | Failures by kind (mean per seed) | Episodes | Initial return | Final return | Normalised return (before → after) |\n\
         |---|---|---:|---:|---|---:|---:|---:|---:|\n",
    );
    for task in task_order(res) {
        for m in method_order(res) {
            let Some(r) = res.get(task, m) else { continue };
            let episodes = Stats::of(&r.episodes.iter().map(|&e| e as f64).collect::<Vec<_>>());
            let norm = match (r.initial_normalized_stats(), r.normalized_stats()) {
                (Some(a), Some(b)) => format!("{:.1} → {:.1}", a.mean, b.mean),
                _ => MISSING.to_string(),
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                task_label(task),
                method_label(m),
                r.seeds.len(),
                pm(r.failure_stats()),
                failures_by_kind_cell(r),
                episodes.map_or(MISSING.to_string(), |e| format!("{:.0}", e.mean)),
                pm(r.initial_return_stats()),
                pm(r.final_return_stats()),
                norm,
            );
        }
    }
    s
}

/// The whole `report.md`: the three tables of the paper, the all-methods table, the figures
/// (paths made relative to `dir`, where the report lives) and the settings the runs used.
pub fn render(
    res: &Results,
    figures: &[PathBuf],
    dir: &Path,
    settings: Option<&serde_json::Value>,
) -> String {
    let mut s = String::from("# farl bench report\n\n");
    let runs: usize = res
        .tasks
        .values()
        .flat_map(|t| t.methods.values())
        .map(|m| m.seeds.len())
        .sum();
    let _ = writeln!(
        s,
        "{runs} runs over {} task(s) and {} method(s). Values are mean ± sample std over seeds; \
         \"{MISSING}\" marks a method without runs. Failure episodes are episodes with at least one \
         constraint-violating step during online fine-tuning; returns are evaluation returns of the \
         policy after fine-tuning; normalised returns put the scripted expert at 100.\n",
        res.tasks.len(),
        method_order(res).len()
    );
    if let Some(v) = res.benchmark_version {
        let _ = writeln!(
            s,
            "FailureBench version {v}: a failure is the task's own (its boundary, a wall or vase \
             contact) or the object leaving the table (`off_table`), each ending the episode; \
             \"All methods\" splits the failure episodes by kind.\n"
        );
    }
    s.push_str("## Failure episodes during fine-tuning: FARL vs Uni-O4\n\n");
    s.push_str(
        "The ratio's interval is the delta method on the log scale over seeds (Student's t), \
         shown where both means are above zero.\n\n",
    );
    s.push_str(&failure_table(res));
    s.push_str("\n## Does fine-tuning improve the policy?\n\n");
    s.push_str(
        "Normalised return of the policy's mean action on fixed evaluation episodes, before and \
         after fine-tuning (mean over seeds). Both evaluations of a seed play the same episodes \
         (the same layouts), so its after minus its before is the policy's change; the column \
         gives the mean of those differences and its 95% Student-t interval over seeds. The training \
         return is that of the episodes run during fine-tuning (sampled actions, through the \
         shield where the method has one) in the first and the last eighth of the online steps.\n\n",
    );
    s.push_str(&improvement_table(res));
    s.push_str(
        "\n## Final return after fine-tuning the same pre-trained policy: FARL vs safe RL\n\n",
    );
    s.push_str(&safe_rl_table(res));
    s.push_str("\n## Ablation: failure episodes of FARL vs Rec-RL critic vs MPPI recovery\n\n");
    s.push_str(&ablation_table(res));
    s.push_str("\n## All methods\n\n");
    s.push_str(&comparison_table(res));
    s.push_str(
        "\n## Pre-training\n\n\
         The task policy handed over against its demos (normalised returns, mean actions), and the \
         world-model critic: the ROC-AUC of C_H for \"a failure within H steps\" on the held-out failure \
         episodes and on failures collected afresh only to judge it, each with a 95% bootstrap \
         interval over the episodes, then the ε_safe calibrated on the held-out ones and the share \
         of their pre-failure steps it flags.\n\n",
    );
    s.push_str(&pretrain_quality_table(res));
    s.push_str(
        "\n## Real interaction before fine-tuning\n\n\
         The pre-training hands over the task-policy member with the best return in real \
         episodes (`handover_eval_episodes` per member). Every method of a task starts from that one \
         pre-training, so these episodes are shared and not counted in the failure episodes \
         above; on a robot their failures are real ones.\n\n",
    );
    s.push_str(&pretrain_interaction_table(res));
    if !figures.is_empty() {
        s.push_str("\n## Figures\n\n");
        for f in figures {
            let rel = f.strip_prefix(dir).unwrap_or(f);
            let name = rel.file_stem().map_or_else(String::new, |n| {
                n.to_string_lossy().replace(['-', '_'], " ")
            });
            let _ = writeln!(s, "![{name}]({})\n", rel.display());
        }
    }
    if let Some(obj) = settings.and_then(|v| v.as_object()) {
        s.push_str("\n## Settings\n\n| Setting | Value |\n|---|---:|\n");
        for (k, v) in obj {
            let _ = writeln!(s, "| {k} | {v} |");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::results::tests::run;

    fn sample() -> Results {
        let runs = vec![
            run("bounded-push", "farl", 0, 60, 400.0),
            run("bounded-push", "farl", 1, 40, 420.0),
            run("bounded-push", "uni-o4", 0, 100, 380.0),
            run("bounded-push", "uni-o4", 1, 100, 390.0),
            run("bounded-push", "ppo-lag", 0, 30, 50.0),
            run("bounded-soccer", "farl", 0, 25, 300.0),
            run("bounded-soccer", "uni-o4", 0, 100, 200.0),
            run("bounded-soccer", "mppi", 0, 70, 100.0),
        ];
        Results::aggregate(&runs).unwrap()
    }

    #[test]
    fn pretrain_interaction_is_one_value_per_shared_pretraining_and_a_spread_otherwise() {
        let t = pretrain_interaction_table(&sample());
        // Soccer's runs all started from seed 0's pre-training (20000 steps); push's from two.
        assert!(t.contains("| Bounded Soccer | 60 | 20000 | 7 |"), "{t}");
        assert!(
            t.contains("| Bounded Push | 60 | 20000.4 ± 0.5 | 7 |"),
            "{t}"
        );
        let report = render(&sample(), &[], Path::new("."), None);
        assert!(
            report.contains("## Real interaction before fine-tuning") && report.contains(&t),
            "{report}"
        );
    }

    #[test]
    fn pretrain_quality_shows_one_shared_pretraining_whole_and_several_as_a_spread() {
        let mut runs = vec![
            run("bounded-soccer", "farl", 0, 25, 300.0),
            run("bounded-soccer", "uni-o4", 0, 100, 200.0),
            run("bounded-push", "farl", 0, 60, 400.0),
            run("bounded-push", "farl", 1, 40, 420.0),
        ];
        let mut older = run("bounded-push", "uni-o4", 0, 100, 380.0);
        older.pretrain_quality = None;
        runs.push(older);
        let t = pretrain_quality_table(&Results::aggregate(&runs).unwrap());
        // Soccer: both methods from seed 0's pre-training; push: seeds 0 and 1 (90 and 91).
        assert!(
            t.contains("| Bounded Soccer | 72.0 | 90.0 | 0.910 (0.870–0.950) | 0.920 (0.910–0.930) | 0.0500 | 0.70 |"),
            "{t}"
        );
        assert!(
            t.contains("| Bounded Push | 72.0 | 90.5 ± 0.7 | 0.910 | 0.920 | 0.0500 | 0.70 |"),
            "{t}"
        );
        let report = render(&sample(), &[], Path::new("."), None);
        assert!(report.contains("## Pre-training"), "{report}");
    }

    #[test]
    fn improvement_is_paired_by_seed_with_a_t_interval_and_training_returns_rise() {
        let t = improvement_table(&sample());
        // FARL on push: before 40 / 42, after 80 / 84 (normalised): differences 40 and 42,
        // mean 41, std √2, t(1) = 12.706: ± 12.7.
        assert!(
            t.contains("| Bounded Push | FARL | 2 | 41.0 | 82.0 | +41.0 [+28.3, +53.7] |"),
            "{t}"
        );
        // One seed: the difference alone.
        assert!(
            t.contains("| Bounded Soccer | FARL | 1 | 30.0 | 60.0 | +30.0 |"),
            "{t}"
        );
        let push = sample();
        let [first, last] = push
            .get("bounded-push", "farl")
            .unwrap()
            .training_return_stats();
        assert!(first.unwrap().mean < last.unwrap().mean);
        let report = render(&push, &[], Path::new("."), None);
        assert!(report.contains("## Does fine-tuning improve the policy?") && report.contains(&t));
    }

    #[test]
    fn failure_ratio_has_a_log_scale_interval() {
        let t = failure_table(&sample());
        // FARL 60 / 40 (mean 50, std 14.1) over Uni-O4 100 / 100: ratio 0.5, se 0.2 on the log
        // scale, t(1) · se = 2.54.
        assert!(t.contains("| 0.50× [0.04, 6.35] |"), "{t}");
    }

    #[test]
    fn failure_table_has_reductions_and_their_average() {
        let t = failure_table(&sample());
        // push: uni 100, farl 50 -> 50%; soccer: 100 vs 25 -> 75%; average 62.5%
        assert!(
            t.contains("| Bounded Push | 100.00 ± 0.00 | **50.00 ± 14.14** | 50.0% |"),
            "{t}"
        );
        assert!(
            t.contains("| Bounded Soccer | 100.00 ± 0.00 | **25.00 ± 0.00** | 75.0% |"),
            "{t}"
        );
        assert!(t.contains("**62.5%**"), "{t}");
    }

    #[test]
    fn missing_methods_show_a_dash() {
        let res = sample();
        let t = safe_rl_table(&res);
        assert!(t.contains("| **410.00 ± 14.14** |"), "{t}");
        assert!(t.contains("| PPO-Lag | 50.00 ± 0.00 | — |"), "{t}");
        assert!(t.contains("| CPO | — | — |"), "{t}");
        let a = ablation_table(&res);
        assert!(
            a.contains("| Bounded Push | 50.00 ± 14.14 | — | — |"),
            "{a}"
        );
        assert!(
            a.contains("| Bounded Soccer | **25.00 ± 0.00** | — | 70.00 ± 0.00 |"),
            "{a}"
        );
        let empty = failure_table(&Results::default());
        assert!(empty.contains("**—**"), "{empty}");
    }

    #[test]
    fn report_has_the_three_tables_and_links_figures() {
        let dir = Path::new("/x/out");
        let figs = vec![dir.join("figures/failure-episodes.png")];
        let settings = serde_json::json!({"steps": 20000});
        let r = render(&sample(), &figs, dir, Some(&settings));
        for h in [
            "## Failure episodes during fine-tuning: FARL vs Uni-O4",
            "## Final return after fine-tuning the same pre-trained policy",
            "## Ablation: failure episodes of FARL vs Rec-RL critic vs MPPI recovery",
            "## All methods",
            "![failure episodes](figures/failure-episodes.png)",
            "8 runs over 2 task(s) and 4 method(s)",
            "| steps | 20000 |",
        ] {
            assert!(r.contains(h), "missing `{h}` in\n{r}");
        }
        let c = comparison_table(&sample());
        assert!(
            c.contains(
                "| Bounded Push | FARL | 2 | 50.00 ± 14.14 | boundary 49.0, off_table 1.0 |"
            ),
            "{c}"
        );
        assert!(r.contains("FailureBench version 2:"), "{r}");
    }

    #[test]
    fn ties_are_not_bold() {
        assert_eq!(best(&[Some(1.0), Some(1.0)], true), None);
        assert_eq!(best(&[Some(1.0), None], true), None);
        assert_eq!(best(&[Some(3.0), Some(1.0), None], false), Some(0));
    }
}
