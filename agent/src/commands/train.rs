//! `gcl train`, `gcl eval` and `gcl demo`: guided cost learning from the command line.
//!
//! A run folder holds `config.toml` (the resolved settings: every default filled in, the demos
//! path absolute, the cost's sizes), `metrics.jsonl` (one line per iteration),
//! `checkpoint.safetensors` (written atomically after each iteration), `progress.png` (IOC
//! loss, true cost and task metric per iteration) and, for 2D tasks, `cost_map.png` (the
//! learned cost over positions with the demos and the latest samples drawn on it).

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::error::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};

use crate::algorithm::gcl::config::{TrainConfig, TrainSettings};
use crate::algorithm::gcl::{DemoData, Gcl, GclConfig, GclSummary, mean_cost};
use crate::algorithm::optimize::{self, TaskInfo};
use crate::cost::{BoxedCost, Cost, task_description};
use crate::io::demos::Demos;
use crate::io::gcl_checkpoint as checkpoint;
use crate::report::plot::{self, Overlay};
use crate::run::RunFolder;
use crate::sample::SampleSet;
use crate::sampler::{Sampler, SamplerOptions};
use gymwire_bridge::zenoh_transport::ZenohOptions;
use gymwire_proto::CostSpec;

/// A connected run: env, task, demos, config.
pub(crate) struct Session {
    pub(crate) sampler: Sampler,
    pub(crate) task: TaskInfo,
    pub(crate) config: GclConfig,
    pub(crate) resolved: TrainConfig,
    pub(crate) demos: DemoData,
    pub(crate) true_cost: Option<BoxedCost>,
}

impl Session {
    /// Connects to the env, reads the demos, resolves every setting.
    pub(crate) fn open(train: &TrainConfig, zenoh: &ZenohOptions) -> Result<Session> {
        let raw = Demos::load(&train.demos).with_context(|| format!("reading the demos {}", train.demos.display()))?;
        let env_id = (!train.env_id.is_empty()).then(|| train.env_id.clone());
        let opts = SamplerOptions { env_id, parallel: train.parallel, zenoh: zenoh.clone(), ..Default::default() };
        let sampler = Sampler::connect(&train.env, &opts)?;
        let (dx, du) = sampler.dims();
        let true_cost = match crate::cost::true_cost(sampler.spec(), dx, du) {
            Ok(c) => Some(c),
            Err(e) => {
                if task_description(sampler.spec()).contains_key("cost") {
                    eprintln!("gcl: warning: the env's true cost is not used: {e}");
                }
                None
            }
        };
        let true_wu = crate::cost::cost_spec(sampler.spec()).ok().map(|c| c.action_weight());
        let network = crate::cost::cost_network(sampler.spec())?;
        let mut config = train.gcl_config(network.as_ref(), dx, true_wu)?;
        if config.run.conditions.is_empty() {
            let mut c = raw.conditions.clone();
            c.sort_unstable();
            config.run.conditions = c;
        }
        if config.run.horizon.is_none() {
            config.run.horizon = Some(raw.horizon);
        }
        let task = TaskInfo::new(sampler.spec(), dx, du, &config.run)?;
        let demos = DemoData::new(&raw, &task, &config)?;
        for n in &demos.notes {
            eprintln!("gcl: demo density: {n}");
        }
        for w in &demos.warnings {
            eprintln!("gcl: warning: demo density: {w}");
        }
        let mut resolved = train.clone();
        resolved.demos = std::path::absolute(&train.demos).unwrap_or_else(|_| train.demos.clone());
        resolved.conditions = config.run.conditions.clone();
        resolved.horizon = config.run.horizon;
        resolved.cost.hidden = Some(config.cost.hidden.clone());
        resolved.cost.features = Some(config.cost.features);
        resolved.cost.action_weight = Some(config.cost.action_weight);
        resolved.cost.init = Some(config.cost.init);
        resolved.init_var = Some(config.run.init_var.unwrap_or_else(|| optimize::default_init_var(sampler.spec())));
        config.run.init_var = resolved.init_var;
        Ok(Session { sampler, task, config, resolved, demos, true_cost })
    }

    pub(crate) fn true_cost(&self) -> Option<&(dyn Cost + Sync)> {
        self.true_cost.as_deref().map(|c| c as &(dyn Cost + Sync))
    }
}

/// A `gcl train` run folder being written.
pub(crate) struct TrainFolder {
    folder: RunFolder,
    /// The settings as JSON, saved in every checkpoint.
    settings: String,
}

impl TrainFolder {
    /// Opens `dir` for `session`; resumes the checkpoint there when its settings match (but for
    /// the address and the iterations), refusing it, with the settings that differ, when they
    /// do not.
    pub(crate) fn open(dir: &Path, session: &Session) -> Result<(TrainFolder, Option<Gcl>)> {
        let mut folder = RunFolder::create(dir)?;
        let settings = TrainSettings { config: session.resolved.clone(), resolved: session.config.clone() };
        let ckpt = folder.path("checkpoint.safetensors");
        let resumed =
            checkpoint::load_if_present(&ckpt, session.config.run.algorithm, &session.config.cost, session.task.dx)?;
        let gcl = match resumed {
            Some((gcl, saved)) => {
                folder.check_settings(&saved, &settings)?;
                check_conditions(&ckpt, &gcl, &session.task)?;
                Some(gcl)
            }
            None => None,
        };
        folder.keep_metrics(gcl.as_ref().map_or(0, Gcl::iteration_count))?;
        folder.write_settings("config.toml", &session.resolved)?;
        Ok((TrainFolder { folder, settings: serde_json::to_string(&settings)? }, gcl))
    }

    /// After an iteration: the metrics line, the checkpoint, the plots.
    fn record(&mut self, s: &GclSummary, gcl: &Gcl, task: &TaskInfo, demos: &DemoData) -> Result<()> {
        self.folder.push_metrics(s)?;
        checkpoint::save(&self.folder.path("checkpoint.safetensors"), gcl, &self.settings)?;
        let f = &self.folder;
        let mut series: Vec<(String, Vec<f64>)> = vec![
            ("IOC loss (last minibatch)".into(), f.column(|h| h["ioc"]["last"]["total"].as_f64())),
            (
                "effective sample size of the partition estimate (demos + samples)".into(),
                f.column(|h| h["partition"]["ess"].as_f64()),
            ),
            ("true cost of the samples".into(), f.column(|h| h["true_cost"].as_f64())),
            ("learned cost of the samples".into(), f.column(|h| h["learned_cost"].as_f64())),
        ];
        for (name, _) in &s.metrics {
            series.push((format!("{name} (last step, mean over samples)"), f.column(|h| h["metrics"][name].as_f64())));
        }
        let refs: Vec<(&str, &[f64])> = series.iter().map(|(n, v)| (n.as_str(), v.as_slice())).collect();
        let png = |c: &plot::Canvas| c.to_png().context("encoding a PNG");
        f.write("progress.png", &png(&plot::line_charts("gcl train", &refs))?)?;
        if let Some(map) = cost_map(gcl, task, demos) {
            f.write("cost_map.png", &png(&map)?)?;
        }
        Ok(())
    }
}

/// A checkpoint must hold as many conditions as the config trains.
fn check_conditions(ckpt: &Path, gcl: &Gcl, task: &TaskInfo) -> Result<()> {
    if gcl.algorithm.conditions().len() != task.conditions.len() {
        bail!(
            "{}: the checkpoint has {} conditions, the config {}",
            ckpt.display(),
            gcl.algorithm.conditions().len(),
            task.conditions.len()
        );
    }
    Ok(())
}

fn format_summary(s: &GclSummary) -> String {
    let metrics: String = s.metrics.iter().map(|(k, v)| format!("  {k} {v:.4}")).collect();
    format!(
        "itr {:3}  ioc {:9.3} → {:9.3}  ess {:6.2}/{}  learned {:9.3}  true {}  kl {:7.3}/{:7.3}  step {:5.3}{metrics}  [{:.1} s: sample {:.1}, ioc {:.1}, dyn {:.1}, policy {:.1}]",
        s.iteration,
        s.ioc.first.total,
        s.ioc.last.total,
        s.partition.ess,
        s.partition.trajectories,
        s.learned_cost,
        s.true_cost.map_or("—".into(), |c| format!("{c:9.3}")),
        s.kl,
        s.kl_target,
        s.step_mult,
        s.seconds.total,
        s.seconds.sampling,
        s.seconds.ioc,
        s.seconds.dynamics,
        s.seconds.policy,
    )
}

/// The learned state cost (velocity 0) over the positions the demos cover, with the demos and
/// the latest samples drawn on it: for tasks whose state is `[px, py, vx, vy]` with a 2D action,
/// as their handshake says (a nav2d cost, or a quadratic one of that shape: the point masses).
pub(crate) fn cost_map(gcl: &Gcl, task: &TaskInfo, demos: &DemoData) -> Option<plot::Canvas> {
    let planar = match &task.cost {
        Some(CostSpec::Nav2d(_)) => true,
        Some(CostSpec::Quadratic { .. }) => (task.dx, task.du) == (4, 2),
        _ => false,
    };
    if !planar {
        return None;
    }
    let dx = task.dx;
    let paths = |s: &SampleSet| -> Vec<Vec<(f64, f64)>> {
        (0..s.len()).map(|n| s.states(n).chunks(dx).map(|x| (x[0], x[1])).collect()).collect()
    };
    let demos = paths(&demos.samples);
    let latest: Vec<Vec<(f64, f64)>> = gcl.background.iter().filter_map(|b| b.last()).flat_map(paths).collect();
    let (mut lo, mut hi) = ((f64::INFINITY, f64::INFINITY), (f64::NEG_INFINITY, f64::NEG_INFINITY));
    for &(x, y) in demos.iter().chain(&latest).flatten() {
        lo = (lo.0.min(x), lo.1.min(y));
        hi = (hi.0.max(x), hi.1.max(y));
    }
    if !(lo.0.is_finite() && hi.0.is_finite()) {
        return None;
    }
    let pad = 0.15 * (hi.0 - lo.0).max(hi.1 - lo.1).max(0.5);
    let (xr, yr) = ((lo.0 - pad, hi.0 + pad), (lo.1 - pad, hi.1 + pad));
    let (nx, ny) = (120, 100);
    let cost = gcl.cost();
    let mut x = vec![0.0; dx];
    let mut field = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            x[0] = xr.0 + (xr.1 - xr.0) * i as f64 / (nx - 1) as f64;
            x[1] = yr.0 + (yr.1 - yr.0) * j as f64 / (ny - 1) as f64;
            field.push(cost.state_cost(&x));
        }
    }
    let overlays = [
        Overlay { label: "demos", color: [255, 255, 255], width: 2, lines: demos, end_marker: true },
        Overlay { label: "latest samples", color: [230, 60, 40], width: 1, lines: latest, end_marker: true },
    ];
    let title = format!("learned cost (v = 0), iteration {}", gcl.iteration_count());
    Some(plot::heat_map(&title, &field, nx, ny, xr, yr, &overlays))
}

/// The outcome of [`train`].
pub(crate) struct Trained {
    pub(crate) session: Session,
    pub(crate) gcl: Gcl,
    pub(crate) history: Vec<GclSummary>,
    pub(crate) seconds: f64,
}

/// Where [`train`] shows its progress.
#[derive(Clone, Copy)]
pub(crate) enum Progress<'a> {
    /// Nothing (a checkpoint reloaded, a benchmark).
    Quiet,
    /// A bar of its own on stderr, and each iteration's line.
    Bar,
    /// A bar among others (units run at once), each iteration's line tagged with the label.
    Multi(&'a indicatif::MultiProgress, &'a str),
}

/// Runs (or resumes) GCL into `dir`, showing its progress as `progress` says;
/// `zenoh` is the network of a `zenoh:` env address.
pub(crate) fn train(train: &TrainConfig, dir: &Path, progress: Progress<'_>, zenoh: &ZenohOptions) -> Result<Trained> {
    let quiet = matches!(progress, Progress::Quiet);
    let started = Instant::now();
    let mut session = Session::open(train, zenoh)?;
    let (mut folder, resumed) = TrainFolder::open(dir, &session)?;
    let mut gcl = match resumed {
        Some(g) => {
            eprintln!("gcl train: resuming {} after iteration {}", dir.display(), g.iteration_count());
            g
        }
        None => Gcl::new(&mut session.sampler, &session.task, &session.config, &session.demos)?,
    };
    let (t, c) = (&session.task, &session.config);
    eprintln!(
        "gcl train: {} ({}), dX = {}, dU = {}, T = {}, {} conditions × {} samples, {} demos, {} iterations × {} IOC steps → {}",
        t.env_id,
        train.env,
        t.dx,
        t.du,
        t.horizon,
        t.conditions.len(),
        c.run.samples_per_condition,
        session.demos.trajectories.len(),
        c.run.iterations,
        c.ioc.steps,
        dir.display()
    );
    let (bar, tag) = match progress {
        Progress::Quiet => (ProgressBar::hidden(), String::new()),
        Progress::Bar => (ProgressBar::new(c.run.iterations as u64), String::new()),
        Progress::Multi(m, label) => (m.add(ProgressBar::new(c.run.iterations as u64)), format!("[{label}] ")),
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} iterations  {elapsed_precise}  {msg}  {prefix}")
            .expect("valid template"),
    );
    bar.set_position(gcl.iteration_count().min(c.run.iterations) as u64);
    session.sampler.show_pool_progress(&bar);
    let history = {
        let Session { sampler, task, config, demos, true_cost, .. } = &mut session;
        let true_cost = true_cost.as_deref().map(|c| c as &(dyn Cost + Sync));
        let (task, demos): (&TaskInfo, &DemoData) = (task, demos);
        let r = gcl.run(sampler, task, config, demos, true_cost, |s, g| {
            let line = format!("{tag}{}", format_summary(s));
            // A hidden bar (stderr not a terminal) drops println; the log must still show it.
            if bar.is_hidden() {
                if !quiet {
                    eprintln!("{line}");
                }
            } else {
                bar.println(&line);
            }
            bar.set_message(format!("ioc loss {:.3}", s.ioc.last.total));
            bar.inc(1);
            folder
                .record(s, g, task, demos)
                .map_err(|e| crate::Error::File { path: dir.display().to_string(), reason: format!("{e:#}") })
        });
        bar.finish_and_clear();
        r?
    };
    Ok(Trained { session, gcl, history, seconds: started.elapsed().as_secs_f64() })
}

/// Per-condition results of the final controllers.
#[derive(serde::Serialize)]
pub(crate) struct ConditionEval {
    pub(crate) condition: usize,
    /// Metrics of the controller's mean (no noise).
    #[serde(serialize_with = "crate::run::named_values")]
    pub(crate) mean: Vec<(String, f64)>,
    /// Metrics averaged over noisy samples.
    #[serde(serialize_with = "crate::run::named_values")]
    pub(crate) samples: Vec<(String, f64)>,
    pub(crate) true_cost: Option<f64>,
    pub(crate) learned_cost: f64,
}

/// Runs each condition's final controller: its mean once and `n` noisy samples.
pub(crate) fn evaluate(session: &mut Session, gcl: &Gcl, n: usize) -> Result<Vec<ConditionEval>> {
    let policies = gcl.algorithm.policies();
    let seed = session.config.run.seed;
    let means = optimize::sample_conditions(&mut session.sampler, &session.task, &policies, 1, seed, None)?;
    let noisy =
        optimize::sample_conditions(&mut session.sampler, &session.task, &policies, n, seed, Some(u64::MAX - 1))?;
    let learned = gcl.cost();
    let mut out = Vec::new();
    for (m, (mt, nt)) in means.iter().zip(&noisy).enumerate() {
        let sets = crate::algorithm::gcl::sample_sets(std::slice::from_ref(nt), session.config.run.action_model)?;
        let one = |t: &[gymwire_proto::rollout::Trajectory]| optimize::metric_means(&session.task, &[t.to_vec()]);
        out.push(ConditionEval {
            condition: session.task.conditions[m],
            mean: one(mt),
            samples: one(nt),
            true_cost: match session.true_cost() {
                Some(c) => Some(mean_cost(c, &sets)?),
                None => None,
            },
            learned_cost: mean_cost(&learned, &sets)?,
        });
    }
    Ok(out)
}

fn print_eval(evals: &[ConditionEval]) {
    let names: Vec<String> = evals.first().map(|e| e.mean.iter().map(|(k, _)| k.clone()).collect()).unwrap_or_default();
    let header: String = names.iter().map(|n| format!("  {n:>22} {:>14}", "(samples)")).collect();
    println!("condition{header}  {:>12}  {:>12}", "true cost", "learned cost");
    for e in evals {
        let cols: String = e
            .mean
            .iter()
            .map(|(k, v)| {
                let s = e.samples.iter().find(|(n, _)| n == k).map_or(f64::NAN, |p| p.1);
                format!("  {v:>22.4} {s:>14.4}")
            })
            .collect();
        let tc = e.true_cost.map_or("—".to_string(), |c| format!("{c:.3}"));
        println!("{:>9}{cols}  {tc:>12}  {:>12.3}", e.condition, e.learned_cost);
    }
}

/// The `--json` line of `gcl train` (`history` empty for `gcl eval`).
#[derive(serde::Serialize)]
struct TrainSummary<'a> {
    run_dir: &'a Path,
    #[serde(skip_serializing_if = "Option::is_none")]
    env_id: Option<&'a str>,
    iterations: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    history: Option<&'a [GclSummary]>,
    #[serde(rename = "final")]
    final_controllers: &'a [ConditionEval],
    #[serde(skip_serializing_if = "Option::is_none")]
    seconds: Option<f64>,
}

/// `gcl train`: `--config FILE` into `run_dir`, or `--resume DIR`.
pub fn run_train(
    config: Option<&Path>,
    resume: Option<&Path>,
    run_dir: Option<&Path>,
    iterations: Option<usize>,
    json_out: bool,
    zenoh: &ZenohOptions,
) -> Result<()> {
    let (mut train_config, dir) = match (config, resume) {
        (Some(file), None) => {
            let c = TrainConfig::load(file)?;
            let dir = match run_dir {
                Some(d) => d.to_path_buf(),
                None => PathBuf::from("runs").join(file.file_stem().unwrap_or_default()),
            };
            (c, dir)
        }
        (None, Some(dir)) => {
            let c = TrainConfig::load(&dir.join("config.toml"))
                .with_context(|| format!("{} is not a run folder (its config.toml cannot be read)", dir.display()))?;
            if !dir.join("checkpoint.safetensors").exists() {
                // Killed before its first iteration was saved: nothing to keep, and the run is
                // seeded, so starting over from its resolved config is the same run.
                eprintln!(
                    "gcl: {} has no checkpoint yet (stopped during its first iteration); starting over from its \
                     config.toml",
                    dir.display()
                );
            }
            (c, dir.to_path_buf())
        }
        _ => bail!("gcl train needs exactly one of --config FILE (a new or matching run) and --resume RUN_DIR"),
    };
    if let Some(n) = iterations {
        train_config.iterations = n;
    }
    let t = train(&train_config, &dir, Progress::Bar, zenoh)?;
    let mut session = t.session;
    let n = session.config.run.samples_per_condition;
    let evals = evaluate(&mut session, &t.gcl, n)?;
    print_eval(&evals);
    println!("{} iterations in {:.1} s; run folder {}", t.gcl.iteration_count(), t.seconds, dir.display());
    if json_out {
        let summary = TrainSummary {
            run_dir: &dir,
            env_id: Some(&session.task.env_id),
            iterations: t.gcl.iteration_count(),
            history: Some(&t.history),
            final_controllers: &evals,
            seconds: Some(t.seconds),
        };
        println!("{}", serde_json::to_string(&summary)?);
    }
    Ok(())
}

/// `gcl eval RUN_DIR`: the final metric per condition of a run's controllers.
pub fn run_eval(dir: &Path, samples: usize, json_out: bool, zenoh: &ZenohOptions) -> Result<()> {
    let c = TrainConfig::load(&dir.join("config.toml"))
        .with_context(|| format!("{} is not a run folder (its config.toml cannot be read)", dir.display()))?;
    let mut session = Session::open(&c, zenoh)?;
    let ckpt = dir.join("checkpoint.safetensors");
    let (gcl, _) = checkpoint::load(&ckpt, session.config.run.algorithm, &session.config.cost, session.task.dx)?;
    check_conditions(&ckpt, &gcl, &session.task)?;
    let evals = evaluate(&mut session, &gcl, samples.max(1))?;
    print_eval(&evals);
    if json_out {
        let summary = TrainSummary {
            run_dir: dir,
            env_id: None,
            iterations: gcl.iteration_count(),
            history: None,
            final_controllers: &evals,
            seconds: None,
        };
        println!("{}", serde_json::to_string(&summary)?);
    }
    Ok(())
}
