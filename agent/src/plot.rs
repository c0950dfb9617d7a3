//! A dependency-free SVG line chart for run directories: one panel per series against the
//! iteration number, with its range printed, so that progress is visible in any browser.

use std::fmt::Write;

/// Panels stacked vertically, one per `(name, values)`; non-finite values are skipped.
pub fn line_chart_svg(title: &str, series: &[(&str, &[f64])]) -> String {
    let (w, ph, top, left, right) = (640.0, 150.0, 30.0, 70.0, 20.0);
    let h = top + ph * series.len() as f64 + 10.0;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="11">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(s, r#"<text x="{left}" y="18" font-size="13">{}</text>"#, escape(title));
    for (i, (name, values)) in series.iter().enumerate() {
        let y0 = top + ph * i as f64;
        let (px, py, pw, pht) = (left, y0 + 15.0, w - left - right, ph - 40.0);
        let finite: Vec<(usize, f64)> = values.iter().copied().enumerate().filter(|(_, v)| v.is_finite()).collect();
        let (lo, hi) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &(_, v)| (a.min(v), b.max(v)));
        let _ = writeln!(s, r#"<text x="{px}" y="{}">{}</text>"#, y0 + 10.0, escape(name));
        let _ = writeln!(s, r##"<rect x="{px}" y="{py}" width="{pw}" height="{pht}" fill="none" stroke="#999"/>"##);
        if finite.is_empty() {
            continue;
        }
        let span = if hi > lo { hi - lo } else { 1.0 };
        let n = values.len().max(2) - 1;
        let pts: Vec<String> = finite
            .iter()
            .map(|&(k, v)| {
                let x = px + pw * k as f64 / n as f64;
                let y = py + pht - pht * (v - lo) / span;
                format!("{x:.1},{y:.1}")
            })
            .collect();
        let _ =
            writeln!(s, r##"<polyline fill="none" stroke="#1f5fbf" stroke-width="1.5" points="{}"/>"##, pts.join(" "));
        let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="end">{}</text>"#, px - 4.0, py + 9.0, fmt(hi));
        let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="end">{}</text>"#, px - 4.0, py + pht, fmt(lo));
        let _ = writeln!(s, r#"<text x="{px}" y="{}">0</text>"#, py + pht + 12.0);
        let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="end">iteration {n}</text>"#, px + pw, py + pht + 12.0);
    }
    s.push_str("</svg>\n");
    s
}

fn fmt(v: f64) -> String {
    if v != 0.0 && (v.abs() >= 1e4 || v.abs() < 1e-2) { format!("{v:.3e}") } else { format!("{v:.4}") }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chart_has_one_polyline_per_series_and_its_range() {
        let svg = line_chart_svg("run <1>", &[("cost", &[3.0, 2.0, 1.0]), ("kl", &[f64::NAN, 0.5, 0.25])]);
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(svg.contains("run &lt;1&gt;") && svg.contains(">3.0000<") && svg.contains(">1.0000<"));
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>\n"));
    }
}
