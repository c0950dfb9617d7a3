//! The experiment's Markdown: the tables of the main comparison, the ablation and the
//! generalization runs, and the paper's claims with their intervals over seeds.

use super::*;

impl Experiment {
    pub(super) fn markdown(&self, t: &Tables, usage: &Usage, a: &ExperimentArgs<'_>) -> String {
        let c = &self.cfg;
        let m = &c.metric;
        let per_itr = (c.train.conditions.len() * c.train.samples_per_condition) as f64;
        let mut s = String::new();
        let cmd = format!("gcl experiment --config {}{}", a.config.display(), if a.tiny { " --tiny" } else { "" });
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        s += &format!(
            "Command: `{cmd}`; {:.1} min wall-clock ({} units at once) and {:.1} min of the units' own times \
             summed, each over every invocation, resumes included; peak memory {} (agent) + {} (env server); \
             {cores} cores.\n\n",
            usage.wall_seconds / 60.0,
            usage.jobs.max(1),
            usage.compute_seconds / 60.0,
            mib(usage.peak_agent),
            mib(usage.peak_server)
        );
        s += &format!(
            "Training conditions {:?}, {} samples per condition and iteration, {} seeds; `{m}` at the last step \
             (lower is better), mean ± sd over seeds of the mean over conditions.\n\n",
            c.train.conditions, c.train.samples_per_condition, c.main.seeds
        );
        // Main comparison: the metric against samples.
        let mut budgets = c.main.baseline_budgets.clone();
        if budgets.is_empty() {
            budgets = vec![c.train.iterations];
        }
        budgets.sort_unstable();
        budgets.dedup();
        s += "**Main comparison** (the paper's Figure 2): noisy samples of the controllers after that many samples \
              (GCL: the controllers learned during IOC; RelEnt IRL: its cost re-optimized).\n\n";
        let mut header = vec!["method".to_string()];
        header.extend(budgets.iter().map(|b| format!("{} samples", (*b as f64 * per_itr) as usize)));
        header.push("final, controller means".into());
        if !c.success.is_empty() {
            header.push(format!("{} (samples / means)", c.success));
        }
        let mut table = Table::new(header);
        let row = |name: &str, runs: &[UnitResult], at_budget: &dyn Fn(&UnitResult, usize) -> f64| {
            let mut r = vec![name.to_string()];
            for &b in &budgets {
                let v: Vec<f64> = runs.iter().map(|u| at_budget(u, b)).collect();
                r.push(pm(&v));
            }
            r.push(pm(&runs.iter().map(|u| u.score.means.unwrap_or(f64::NAN)).collect::<Vec<_>>()));
            if !c.success.is_empty() {
                let ss: Vec<Option<f64>> = runs.iter().map(|u| u.score.success_samples).collect();
                let sm: Vec<Option<f64>> = runs.iter().map(|u| u.score.success_means).collect();
                r.push(format!("{} / {}", pct(&ss), pct(&sm)));
            }
            r
        };
        for (init, runs) in &t.main.gcl {
            table.row(row(method_name(*init), runs, &|u, b| at(&u.curve, b as f64 * per_itr)));
        }
        if !t.main.relent.is_empty() {
            table.row(row("RelEnt IRL (re-optimized)", &t.main.relent, &|u, b| {
                u.budgets.iter().find(|x| x.0 == b).map_or(f64::NAN, |x| x.2.samples)
            }));
        }
        let mut demos = vec!["demos (reference)".to_string()];
        demos.extend(std::iter::repeat_n(format!("{:.4}", t.demo.samples), budgets.len()));
        demos.push("—".into());
        if !c.success.is_empty() {
            demos.push(t.demo.success_samples.map_or("—".into(), |v| format!("{:.0}%", 100.0 * v)));
        }
        table.row(demos);
        if let Some(d) = &t.demonstrator {
            let mut r =
                vec![format!("demonstrator: the demos' controllers, {DEMONSTRATOR_SAMPLES} rollouts per condition")];
            r.extend(std::iter::repeat_n(format!("{:.4}", d.samples), budgets.len()));
            r.push(d.means.map_or("—".into(), |v| format!("{v:.4}")));
            if !c.success.is_empty() {
                r.push(match (d.success_samples, d.success_means) {
                    (Some(a), Some(b)) => format!("{:.0}% / {:.0}%", 100.0 * a, 100.0 * b),
                    _ => "—".into(),
                });
            }
            table.row(r);
        }
        s += &table.to_markdown();
        s += "\n";
        // Ablation.
        if !t.ablation.is_empty() {
            s += "**Regularization ablation** (Appendix E): final noisy samples";
            if c.success.is_empty() {
                s += ".\n\n";
            } else {
                s += &format!(", and `{}` of samples / means.\n\n", c.success);
            }
            let mut header = vec!["init", "variant", "runs", "final (samples)", "final (means)"];
            if !c.success.is_empty() {
                header.push("success");
            }
            let mut table = Table::new(header);
            for (variant, init, runs) in &t.ablation {
                let mut r = vec![
                    init_name(*init).to_string(),
                    variant.name().to_string(),
                    runs.len().to_string(),
                    pm(&runs.iter().map(|u| u.score.samples).collect::<Vec<_>>()),
                    pm(&runs.iter().map(|u| u.score.means.unwrap_or(f64::NAN)).collect::<Vec<_>>()),
                ];
                if !c.success.is_empty() {
                    let ss: Vec<Option<f64>> = runs.iter().map(|u| u.score.success_samples).collect();
                    let sm: Vec<Option<f64>> = runs.iter().map(|u| u.score.success_means).collect();
                    r.push(format!("{} / {}", pct(&ss), pct(&sm)));
                }
                table.row(r);
            }
            s += &table.to_markdown();
            s += "\n";
        }
        // Generalization.
        if !c.generalization.held_out.is_empty() {
            s += &format!(
                "**Generalization**: each learned cost re-optimized ({} iterations, from zero-mean controllers) from {} \
                 held-out starts, against the controllers learned during IOC on the training conditions; noisy \
                 samples / controller means.\n\n",
                c.generalization.reoptimize_iterations,
                c.generalization.held_out.len()
            );
            let mut table =
                Table::new(["method", "IOC controllers, training conditions", "re-optimized cost, held-out starts"]);
            let mut rows: Vec<(String, &Vec<UnitResult>)> =
                t.main.gcl.iter().map(|(i, r)| (method_name(*i).to_string(), r)).collect();
            if !t.main.relent.is_empty() {
                rows.push(("RelEnt IRL (largest budget)".into(), &t.main.relent));
            }
            for (name, runs) in rows {
                let train_cell = if name.starts_with("RelEnt") {
                    "— (no controllers of its own)".to_string()
                } else {
                    format!(
                        "{} / {}",
                        pm(&runs.iter().map(|u| u.score.samples).collect::<Vec<_>>()),
                        pm(&runs.iter().map(|u| u.score.means.unwrap_or(f64::NAN)).collect::<Vec<_>>())
                    )
                };
                let h: Vec<&Score> = runs.iter().filter_map(|u| u.held_out.as_ref()).collect();
                let held_out = format!(
                    "{} / {}",
                    pm(&h.iter().map(|x| x.samples).collect::<Vec<_>>()),
                    pm(&h.iter().map(|x| x.means.unwrap_or(f64::NAN)).collect::<Vec<_>>())
                );
                table.row([name, train_cell, held_out]);
            }
            s += &table.to_markdown();
            s += "\n";
        }
        s += &self.claims(t);
        let plots = ["distance_vs_samples.png", "cost_along_trajectories.png", "trajectories.png", "frames.png"];
        s += &format!(
            "Plots in the run folder ({}): {}.\n",
            self.dir.display(),
            plots.iter().map(|p| format!("`{p}`")).collect::<Vec<_>>().join(", ")
        );
        s
    }

    /// The paper's claims as paired comparisons over seeds, each with its 95% interval: a claim
    /// holds only where the interval lies on its side.
    fn claims(&self, t: &Tables) -> String {
        let c = &self.cfg;
        let m = &c.metric;
        let seeds = |runs: &[UnitResult]| -> String {
            let s: Vec<String> = runs.iter().filter_map(|u| u.label.rsplit("-s").next().map(str::to_string)).collect();
            s.join(", ")
        };
        let samples = |runs: &[UnitResult]| -> Vec<f64> { runs.iter().map(|u| u.score.samples).collect() };
        let held = |runs: &[UnitResult]| -> Vec<f64> {
            runs.iter().map(|u| u.held_out.as_ref().map_or(f64::NAN, |h| h.samples)).collect()
        };
        let success = |runs: &[UnitResult]| -> Vec<f64> {
            runs.iter().map(|u| u.score.success_samples.unwrap_or(f64::NAN)).collect()
        };
        let ci = |x: &Summary| format!("{:.4} [{:.4}, {:.4}]", x.mean, x.ci95[0], x.ci95[1]);
        // `holds`: the interval is wholly on the claim's side; `opposite`: wholly on the other.
        let verdict = |holds: bool, opposite: bool, x: &Summary| {
            if x.n < 2 {
                "— (one seed)"
            } else if x.sd <= 1e-12 * x.mean.abs().max(1.0) {
                // Identical differences on a handful of seeds (a success rate in 5% steps), but
                // for rounding: a zero-width interval is no estimate of anything.
                "— (no spread over seeds)"
            } else if holds {
                "**holds**"
            } else if opposite {
                "**the opposite holds**"
            } else {
                "not at 95%"
            }
        };
        let mut rows = Vec::new();
        // (claim, seeds, statistic, verdict)
        let diff = |claim: String, a: &[UnitResult], av: Vec<f64>, bv: Vec<f64>| {
            let d = paired_difference(&av, &bv);
            (claim, seeds(a), format!("A − B = {}", ci(&d)), verdict(d.below(0.0), d.above(0.0), &d))
        };
        let relent = &t.main.relent;
        for (init, runs) in &t.main.gcl {
            if !relent.is_empty() {
                rows.push(diff(
                    format!("{} ends nearer than RelEnt IRL (A: GCL, B: RelEnt, final `{m}`)", method_name(*init)),
                    runs,
                    samples(runs),
                    samples(relent),
                ));
            }
        }
        let find = |v: Variant, i: PolicyInit| t.ablation.iter().find(|(vv, ii, _)| *vv == v && *ii == i).map(|x| &x.2);
        for init in &c.ablation.inits {
            let Some(full) = find(Variant::Full, *init) else { continue };
            for v in [Variant::NoLcr, Variant::NoMono] {
                let Some(other) = find(v, *init) else { continue };
                let n = full.len().min(other.len());
                rows.push(diff(
                    format!("{} init: full ends nearer than {} (final `{m}`)", init_name(*init), v.name()),
                    &full[..n],
                    samples(&full[..n]),
                    samples(&other[..n]),
                ));
                if !c.success.is_empty() {
                    let d = paired_difference(&success(&other[..n]), &success(&full[..n]));
                    rows.push((
                        format!(
                            "{} init: full inserts more often than {} (A: {}, B: full)",
                            init_name(*init),
                            v.name(),
                            v.name()
                        ),
                        seeds(&full[..n]),
                        format!("A − B = {}", ci(&d)),
                        verdict(d.below(0.0), d.above(0.0), &d),
                    ));
                }
            }
        }
        if !c.generalization.held_out.is_empty() {
            for (init, runs) in &t.main.gcl {
                let r = paired_ratio(&held(runs), &samples(runs));
                rows.push((
                    format!(
                        "{}: cost re-optimized from held-out starts within 1.5× of the IOC controllers",
                        method_name(*init)
                    ),
                    seeds(runs),
                    format!("held-out / training = {}", ci(&r)),
                    verdict(r.below(1.5), r.above(1.5), &r),
                ));
                if !relent.is_empty() {
                    let d = paired_difference(&held(runs), &held(relent));
                    rows.push((
                        format!("{}: re-optimized cost beats RelEnt IRL's from held-out starts", method_name(*init)),
                        seeds(runs),
                        format!("A − B = {}", ci(&d)),
                        verdict(d.below(0.0), d.above(0.0), &d),
                    ));
                }
            }
        }
        let demo = t.demo.samples;
        for (init, runs) in &t.main.gcl {
            let r = Summary::of(&samples(runs).iter().map(|v| v / demo).collect::<Vec<_>>());
            rows.push((
                format!("{}: final `{m}` relative to the demos' ({demo:.4})", method_name(*init)),
                seeds(runs),
                format!("GCL / demos = {}", ci(&r)),
                if r.n < 2 { "— (one seed)" } else { "(a ratio, no claim)" },
            ));
            if let Some(d) = &t.demonstrator {
                let r = Summary::of(&samples(runs).iter().map(|v| v / d.samples).collect::<Vec<_>>());
                rows.push((
                    format!(
                        "{}: final `{m}` relative to the demonstrator's expectation ({:.4})",
                        method_name(*init),
                        d.samples
                    ),
                    seeds(runs),
                    format!("GCL / demonstrator = {}", ci(&r)),
                    if r.n < 2 { "— (one seed)" } else { "(a ratio, no claim)" },
                ));
            }
        }
        if rows.is_empty() {
            return String::new();
        }
        let mut table = Table::new(["claim", "seeds", "statistic", "verdict"]);
        for (claim, seeds, stat, v) in rows {
            table.row([claim, seeds, stat, v.to_string()]);
        }
        format!(
            "**Claims at 95% confidence**: each a statistic over seeds, paired by seed, as mean [95% interval] \
             (Student's t); a claim holds only where the whole interval is on its side.\n\n{table}\n"
        )
    }
}

fn mib(b: Option<u64>) -> String {
    b.map_or("—".into(), |b| format!("{:.0} MiB", b as f64 / (1u64 << 20) as f64))
}

#[cfg(test)]
mod tests {
    use super::super::fixture;
    use super::*;

    #[test]
    fn the_markdown_has_every_table_with_rows_of_equal_width() {
        let dir = std::env::temp_dir().join(format!("gcl-exp-tables-{}", std::process::id()));
        let x = fixture::experiment(&dir);
        let zenoh = ZenohOptions::default();
        let args = ExperimentArgs {
            config: Path::new("configs/fixture.toml"),
            run_dir: None,
            markdown: None,
            tiny: true,
            json: false,
            zenoh: &zenoh,
            jobs: 2,
        };
        let usage = Usage {
            compute_seconds: 90.0,
            wall_seconds: 48.0,
            jobs: 2,
            peak_agent: Some(300 << 20),
            peak_server: None,
        };
        let md = x.markdown(&fixture::tables(), &usage, &args);
        assert!(md.contains("`gcl experiment --config configs/fixture.toml --tiny`"), "{md}");
        assert!(md.contains("0.8 min wall-clock (2 units at once) and 1.5 min") && md.contains("300 MiB"), "{md}");
        assert!(md.contains("**Main comparison**"), "{md}");
        // Both GCL arms, the baseline and the ablation arm each have a row.
        for needle in ["RelEnt", "no_lcr", "10 samples", "20 samples"] {
            assert!(md.contains(needle), "no {needle:?} in\n{md}");
        }
        // Every Markdown table is rectangular: each row has as many cells as its header.
        let mut width = None;
        for line in md.lines() {
            if line.starts_with('|') {
                let cells = line.matches('|').count();
                assert_eq!(*width.get_or_insert(cells), cells, "ragged table row {line:?} in\n{md}");
            } else {
                width = None;
            }
        }
        // The fixture's paired differences are equal on both seeds but for rounding (0.11 − 0.41
        // is −0.30000000000000004): no claim may rest on an interval that narrow.
        assert!(!md.contains("**holds**"), "{md}");
        assert_eq!(md.matches("— (no spread over seeds)").count(), 2, "{md}");
        // Means ± sd over the two seeds: gcl-zero's controller means end at 0.09 and 0.099.
        assert!(md.contains("| GCL, random init | 1.0050 ± 0.0071 | 0.5050 ± 0.0071 | 0.0945 ± 0.0064 |"), "{md}");
    }

    #[test]
    fn helpers_summarize_seeds_and_curves() {
        assert_eq!(mean(&[1.0, 2.0, 3.0]), 2.0);
        assert!((sd(&[1.0, 2.0, 3.0]) - 1.0).abs() < 1e-12);
        assert_eq!(at(&[(10.0, 1.0), (20.0, 0.5)], 20.0), 0.5);
        assert!(pm(&[1.0, 3.0]).contains('±'));
        assert_eq!(mib(None), "—");
    }
}
