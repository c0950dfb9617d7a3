//! The experiment's figures: the metric against samples, the costs along the trajectories, the
//! rendered final frames and the state-plane sketch.

use super::*;

impl Experiment {
    pub(super) fn plots(&self, t: &Tables) -> Result<()> {
        let m = &self.cfg.metric;
        let png = |c: &plot::Canvas, name: &str| -> Result<()> {
            write_atomic(&self.dir.join(name), &c.to_png().context("encoding a PNG")?)?;
            Ok(())
        };
        // The metric against samples, averaged over seeds.
        let mean_curve = |runs: &[UnitResult]| -> Vec<(f64, f64)> {
            let xs: Vec<f64> = runs.first().map(|r| r.curve.iter().map(|p| p.0).collect()).unwrap_or_default();
            xs.iter().map(|&x| (x, mean(&runs.iter().map(|r| at(&r.curve, x)).collect::<Vec<_>>()))).collect()
        };
        let mut labels: Vec<String> = t.main.gcl.iter().map(|(i, _)| method_name(*i).to_string()).collect();
        labels.push("RelEnt IRL (re-optimized)".into());
        labels.push("demos".into());
        let mut series = Vec::new();
        for (k, (_, runs)) in t.main.gcl.iter().enumerate() {
            series.push(Series { label: &labels[k], color: PALETTE[k], lines: vec![mean_curve(runs)], dots: true });
        }
        let n = t.main.gcl.len();
        if !t.main.relent.is_empty() {
            series.push(Series {
                label: &labels[n],
                color: PALETTE[3],
                lines: vec![mean_curve(&t.main.relent)],
                dots: true,
            });
        }
        let xmax = series.iter().flat_map(|s| s.lines.iter().flatten()).map(|p| p.0).fold(0.0, f64::max);
        series.push(Series {
            label: &labels[n + 1],
            color: PALETTE[5],
            lines: vec![vec![(0.0, t.demo.samples), (xmax, t.demo.samples)]],
            dots: false,
        });
        let title = format!("{}: {m} at the last step", self.cfg.name);
        png(&plot::xy_chart(&title, "samples used", m, &series, false), "distance_vs_samples.png")?;

        // Cost along the demos and the final samples (seed 0 of the first GCL init).
        if let Some(ca) = t.main.gcl.iter().find_map(|(_, r)| r.first()).and_then(|r| r.cost_along.as_ref()) {
            let idx = |v: &[f64]| vec![v.iter().enumerate().map(|(k, &c)| (k as f64, c)).collect::<Vec<_>>()];
            let mut s = vec![
                Series { label: "learned cost, demos", color: PALETTE[0], lines: idx(&ca.demos_learned), dots: false },
                Series {
                    label: "learned cost, learned controllers",
                    color: PALETTE[1],
                    lines: idx(&ca.samples_learned),
                    dots: false,
                },
            ];
            let learned = plot::xy_chart("learned cost along the trajectories", "time step", "cost", &s, false);
            s.clear();
            if let (Some(d), Some(l)) = (&ca.demos_true, &ca.samples_true) {
                s.push(Series { label: "true cost, demos", color: PALETTE[0], lines: idx(d), dots: false });
                s.push(Series {
                    label: "true cost, learned controllers",
                    color: PALETTE[1],
                    lines: idx(l),
                    dots: false,
                });
                let truth = plot::xy_chart("true cost along the trajectories", "time step", "cost", &s, false);
                png(&plot::Canvas::stack(&[&learned, &truth]), "cost_along_trajectories.png")?;
            } else {
                png(&learned, "cost_along_trajectories.png")?;
            }
        }

        // Rendered last frames of the first training condition, side by side.
        let d = crate::io::demos::Demos::load(&self.demos)?;
        if !self.dir.join("demos_frame.png").exists()
            && let Some(k) = d.conditions.iter().position(|c| self.cfg.train.conditions.first() == Some(c))
        {
            let sampler = self.sampler()?;
            let (dx, du) = sampler.dims();
            let oc = OptimizeConfig {
                conditions: vec![d.conditions[k]],
                horizon: Some(d.horizon),
                ..OptimizeConfig::default()
            };
            let task = TaskInfo::new(sampler.spec(), dx, du, &oc)?;
            drop(sampler);
            if let Some(f) = self.render_final(&task, &d.controllers[k], 0)? {
                png(&f, "demos_frame.png")?;
            }
        }
        let mut frames: Vec<(String, plot::Canvas)> = Vec::new();
        let mut add = |label: &str, path: PathBuf| {
            if let Some(c) = std::fs::read(&path).ok().and_then(|b| plot::Canvas::from_png(&b)) {
                frames.push((label.to_string(), c));
            }
        };
        add("expert (demos)", self.dir.join("demos_frame.png"));
        for (i, _) in &t.main.gcl {
            add(method_name(*i), self.dir.join(format!("main/gcl-{}-s0/frame.png", init_name(*i))));
        }
        add("RelEnt IRL", self.dir.join("main/relent-s0/frame.png"));
        if !frames.is_empty() {
            let title = format!(
                "{}: last frame, condition {} (seed 0)",
                self.cfg.name,
                self.cfg.train.conditions.first().copied().unwrap_or(0)
            );
            png(&plot::frame_strip(&title, &frames), "frames.png")?;
        }

        // Sketch of the final policies in the state plane.
        if let Some([i, j]) = self.sketch {
            let demo_lines: Vec<Vec<(f64, f64)>> = (0..d.len())
                .filter(|&k| self.cfg.train.conditions.contains(&d.conditions[d.condition[k]]))
                .map(|k| {
                    let s = &d.states[k * (d.horizon + 1) * d.dx..(k + 1) * (d.horizon + 1) * d.dx];
                    s.chunks(d.dx).map(|x| (x[i], x[j])).collect()
                })
                .collect();
            let mut series = vec![Series { label: "demos", color: PALETTE[5], lines: demo_lines, dots: false }];
            for (k, (_, runs)) in t.main.gcl.iter().enumerate() {
                if let Some(r) = runs.first() {
                    series.push(Series { label: &labels[k], color: PALETTE[k], lines: r.sketch.clone(), dots: false });
                }
            }
            if let Some(r) = t.main.relent.first() {
                series.push(Series { label: &labels[n], color: PALETTE[3], lines: r.sketch.clone(), dots: false });
            }
            let title = format!("{}: final samples, state[{i}] vs state[{j}] (seed 0)", self.cfg.name);
            let (xl, yl) = (format!("state[{i}]"), format!("state[{j}]"));
            png(&plot::xy_chart(&title, &xl, &yl, &series, true), "trajectories.png")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::fixture;

    #[test]
    fn every_figure_is_written_as_a_png() {
        let dir = std::env::temp_dir().join(format!("gcl-exp-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let x = fixture::experiment(&dir);
        x.plots(&fixture::tables()).unwrap();
        let mut written: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".png"))
            .collect();
        written.sort();
        assert!(written.contains(&"distance_vs_samples.png".to_string()), "{written:?}");
        assert!(written.contains(&"trajectories.png".to_string()), "{written:?}");
        for name in &written {
            let bytes = std::fs::read(dir.join(name)).unwrap();
            let c = crate::report::plot::Canvas::from_png(&bytes).unwrap_or_else(|| panic!("{name} does not decode"));
            assert!(c.width() >= 200 && c.height() >= 150, "{name}: {}×{}", c.width(), c.height());
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
