//! The report's figures, each a function from numbers to SVG text. Elements that carry
//! data have a class (`cell`, `curve`, `chosen`, `held`, `report`, `line`, `bar`) so tests
//! can count them.

use super::svg::{blues, series, Anchor, Svg};

const FONT: f64 = 11.0;
const SMALL: f64 = 9.0;
const GREY: &str = "#666666";
const FRAME: &str = "#cccccc";

/// The success matrix S_{l,K} as a heatmap with the value printed in every cell. A
/// multitask matrix (one row of κ) is drawn as one row.
pub fn matrix_heatmap(matrix: &[Vec<f64>], multitask: bool) -> String {
    let cols = matrix.iter().map(Vec::len).max().unwrap_or(0).max(1);
    let rows = matrix.len().max(1);
    let cell = (520.0 / cols as f64).clamp(22.0, 48.0);
    let (left, top) = (78.0, 46.0);
    let width = (left + cols as f64 * cell + 20.0).max(400.0);
    let mut svg = Svg::new(width, top + rows as f64 * cell + 20.0);
    svg.text(
        (8.0, 16.0),
        FONT + 1.0,
        Anchor::Start,
        "black",
        "success S(l, K): after task l (row), on task K (column)",
    );
    for k in 0..cols {
        svg.text((left + (k as f64 + 0.5) * cell, top - 6.0), SMALL, Anchor::Middle, GREY, &format!("task {k}"));
    }
    let size = (cell * 0.3).min(FONT);
    for (l, row) in matrix.iter().enumerate() {
        let y = top + l as f64 * cell;
        let label = if multitask { "multitask".to_string() } else { format!("after {l}") };
        svg.text((left - 6.0, y + cell / 2.0 + 3.0), SMALL, Anchor::End, GREY, &label);
        for (k, &v) in row.iter().enumerate() {
            let x = left + k as f64 * cell;
            let (fill, light) = blues(v);
            svg.rect((x, y, cell - 1.0, cell - 1.0), &fill, "cell", &format!("S({l}, {k}) = {v:.3}"));
            let ink = if light { "white" } else { "black" };
            svg.text((x + cell / 2.0, y + cell / 2.0 + size / 3.0), size, Anchor::Middle, ink, &format!("{v:.2}"));
        }
    }
    svg.finish()
}

/// The selection curves a run's figure shows.
pub struct Curves<'a> {
    pub epochs: &'a [u32],
    /// One curve per panel.
    pub success: &'a [Vec<f64>],
    /// e* of every curve (index into `epochs`).
    pub chosen: &'a [usize],
    /// S_{K,K} (report set) per curve; empty for a multitask run.
    pub held_at: &'a [f64],
    /// Panel titles.
    pub titles: &'a [String],
}

/// One panel per task: the selection curve S_{K,K,e}, the chosen epoch e*_K (earliest
/// best), and the held part: S_{K,K} on the report set from e*_K to the last epoch.
pub fn learning_curves(c: &Curves) -> String {
    let Curves { epochs, success, chosen, held_at, titles } = *c;
    let (pw, ph) = (210.0, 150.0);
    let (ml, mr, mt, mb) = (34.0, 10.0, 22.0, 28.0);
    let n = success.len().max(1);
    let ncol = n.min(4);
    let nrow = n.div_ceil(ncol);
    let legend = 36.0;
    // Wide enough for the legend.
    let mut svg = Svg::new((ncol as f64 * pw + 10.0).max(560.0), nrow as f64 * ph + legend);
    let first = f64::from(epochs.first().copied().unwrap_or(0));
    let last = f64::from(epochs.last().copied().unwrap_or(1));
    let span = if last > first { last - first } else { 1.0 };
    for (k, curve) in success.iter().enumerate() {
        let (ox, oy) = ((k % ncol) as f64 * pw, (k / ncol) as f64 * ph);
        let (x0, y0, w, h) = (ox + ml, oy + mt, pw - ml - mr, ph - mt - mb);
        let px = |e: usize| x0 + (f64::from(epochs.get(e).copied().unwrap_or(0)) - first) / span * w;
        let py = |v: f64| y0 + (1.0 - v) * h;
        svg.frame((x0, y0, w, h), FRAME);
        let title = titles.get(k).cloned().unwrap_or_else(|| format!("task {k}"));
        svg.text((x0, oy + 14.0), FONT, Anchor::Start, "black", &title);
        for t in [0.0, 0.5, 1.0] {
            svg.line((x0, py(t)), (x0 + w, py(t)), "#eeeeee", "grid");
            svg.text((x0 - 4.0, py(t) + 3.0), SMALL, Anchor::End, GREY, &format!("{t}"));
        }
        for (e, ep) in epochs.iter().enumerate() {
            if epochs.len() <= 10 || e == 0 || e + 1 == epochs.len() {
                svg.text((px(e), y0 + h + 12.0), SMALL, Anchor::Middle, GREY, &ep.to_string());
            }
        }
        let points: Vec<(f64, f64)> = curve.iter().enumerate().map(|(e, &v)| (px(e), py(v))).collect();
        svg.polyline(&points, series(0), 1.5, "", "curve");
        let Some(&c) = chosen.get(k) else { continue };
        if let Some(&v) = curve.get(c) {
            svg.circle((px(c), py(v)), 3.5, series(0), "chosen");
        }
        // A multitask run has no per-task chosen checkpoint on the report set.
        let Some(&s_kk) = held_at.get(k) else { continue };
        if c + 1 < curve.len() {
            let held: Vec<(f64, f64)> = (c..curve.len()).map(|e| (px(e), py(s_kk))).collect();
            svg.polyline(&held, series(1), 2.0, "5,3", "held");
        }
        let (rx, ry) = (px(c), py(s_kk));
        svg.rect((rx - 3.0, ry - 3.0, 6.0, 6.0), series(1), "report", &format!("S({k}, {k}) = {s_kk:.3}, report set"));
    }
    let ly = nrow as f64 * ph + 14.0;
    let what = "selection-set success";
    svg.line((10.0, ly - 4.0), (30.0, ly - 4.0), series(0), "legend");
    svg.text((34.0, ly), SMALL, Anchor::Start, "black", &format!("{what} per evaluated epoch; ● e* (earliest best)"));
    if !held_at.is_empty() {
        svg.line((10.0, ly + 12.0), (30.0, ly + 12.0), series(1), "legend");
        svg.text(
            (34.0, ly + 16.0),
            SMALL,
            Anchor::Start,
            "black",
            "■ S(K, K) of the chosen checkpoint on the report set; dashed: the curve held there for e ≥ e*",
        );
    }
    svg.finish()
}

/// One panel per sub-module: tasks (rows) × experts (columns), the mean coefficient of
/// every expert on each task's data. Rows are as long as the library was at that task.
pub fn activation_panels(submodules: &[String], activation: &[Vec<Vec<f64>>]) -> String {
    let tasks = activation.len();
    let experts = |m: usize| activation.iter().filter_map(|t| t.get(m)).map(Vec::len).max().unwrap_or(0);
    let dmax = (0..submodules.len()).map(experts).max().unwrap_or(1).max(1);
    let cell = (200.0 / dmax as f64).clamp(14.0, 30.0);
    let (ml, mt) = (48.0, 34.0);
    let pw = ml + dmax as f64 * cell + 14.0;
    let ph = mt + tasks as f64 * cell + 10.0;
    let ncol = submodules.len().clamp(1, 3);
    let nrow = submodules.len().div_ceil(ncol).max(1);
    let top = 24.0;
    let vmax = activation.iter().flatten().flatten().fold(0.0_f64, |a, &b| a.max(b));
    let scale = if vmax > 0.0 { vmax } else { 1.0 };
    let mut svg = Svg::new(ncol as f64 * pw + 10.0, top + nrow as f64 * ph);
    svg.text(
        (8.0, 15.0),
        FONT + 1.0,
        Anchor::Start,
        "black",
        &format!("mean router coefficient per expert (colour scale 0 – {scale:.2})"),
    );
    for (m, name) in submodules.iter().enumerate() {
        let (ox, oy) = ((m % ncol) as f64 * pw, top + (m / ncol) as f64 * ph);
        let (x0, y0) = (ox + ml, oy + mt);
        svg.text((x0, oy + 14.0), FONT, Anchor::Start, "black", name);
        for j in 0..experts(m) {
            svg.text((x0 + (j as f64 + 0.5) * cell, y0 - 4.0), SMALL, Anchor::Middle, GREY, &format!("e{j}"));
        }
        for (k, per_module) in activation.iter().enumerate() {
            let y = y0 + k as f64 * cell;
            svg.text((x0 - 4.0, y + cell / 2.0 + 3.0), SMALL, Anchor::End, GREY, &format!("task {k}"));
            for (j, &c) in per_module.get(m).map(Vec::as_slice).unwrap_or(&[]).iter().enumerate() {
                let x = x0 + j as f64 * cell;
                let (fill, light) = blues(c / scale);
                svg.rect(
                    (x, y, cell - 1.0, cell - 1.0),
                    &fill,
                    "cell",
                    &format!("{name}, task {k}, expert {j}: {c:.3}"),
                );
                if cell >= 22.0 {
                    let ink = if light { "white" } else { "black" };
                    svg.text((x + cell / 2.0, y + cell / 2.0 + 3.0), 8.0, Anchor::Middle, ink, &format!("{c:.2}"));
                }
            }
        }
    }
    svg.finish()
}

/// One panel per sub-module: each expert's coefficient over the steps of one episode.
/// `coefficients[step]` is the (M, D) matrix flattened row-major.
pub fn trajectory_lines(submodules: &[String], coefficients: &[Vec<f64>], caption: &str) -> String {
    let m = submodules.len().max(1);
    let d = coefficients.first().map_or(0, |s| s.len() / m);
    let steps = coefficients.len();
    let (pw, ph) = (250.0, 140.0);
    let (ml, mr, mt, mb) = (32.0, 10.0, 22.0, 24.0);
    let ncol = submodules.len().clamp(1, 3);
    let nrow = submodules.len().div_ceil(ncol).max(1);
    let (top, legend) = (24.0, 22.0);
    let vmax = coefficients.iter().flatten().fold(0.0_f64, |a, &b| a.max(b));
    let ymax = if vmax > 2.0 { vmax } else { 2.0 };
    let mut svg = Svg::new(ncol as f64 * pw + 10.0, top + nrow as f64 * ph + legend);
    svg.text((8.0, 15.0), FONT + 1.0, Anchor::Start, "black", caption);
    let xspan = (steps.max(2) - 1) as f64;
    for (mi, name) in submodules.iter().enumerate() {
        let (ox, oy) = ((mi % ncol) as f64 * pw, top + (mi / ncol) as f64 * ph);
        let (x0, y0, w, h) = (ox + ml, oy + mt, pw - ml - mr, ph - mt - mb);
        let px = |s: usize| x0 + s as f64 / xspan * w;
        let py = |v: f64| y0 + (1.0 - v / ymax) * h;
        svg.frame((x0, y0, w, h), FRAME);
        svg.text((x0, oy + 14.0), FONT, Anchor::Start, "black", name);
        for t in [0.0, ymax / 2.0, ymax] {
            svg.text((x0 - 4.0, py(t) + 3.0), SMALL, Anchor::End, GREY, &format!("{t:.1}"));
        }
        svg.text((x0, y0 + h + 12.0), SMALL, Anchor::Start, GREY, "0");
        svg.text((x0 + w, y0 + h + 12.0), SMALL, Anchor::End, GREY, &format!("step {}", steps.saturating_sub(1)));
        for j in 0..d {
            let points: Vec<(f64, f64)> = coefficients
                .iter()
                .enumerate()
                .filter_map(|(s, c)| c.get(mi * d + j).map(|&v| (px(s), py(v))))
                .collect();
            svg.polyline(&points, series(j), 1.2, "", "line");
        }
    }
    let ly = top + nrow as f64 * ph + 12.0;
    for j in 0..d {
        let x = 10.0 + j as f64 * 70.0;
        svg.line((x, ly - 4.0), (x + 18.0, ly - 4.0), series(j), "legend");
        svg.text((x + 22.0, ly), SMALL, Anchor::Start, "black", &format!("expert {j}"));
    }
    svg.finish()
}

/// Storage after every task: coefficient replay against what experience replay would
/// keep, grouped bars on a log scale.
pub fn storage_bars(replay: Option<&[u64]>, er: Option<&[u64]>) -> String {
    let series_list: Vec<(&str, &[u64])> = [("coefficient replay", replay), ("experience replay (20%)", er)]
        .into_iter()
        .filter_map(|(n, s)| s.map(|s| (n, s)))
        .collect();
    let tasks = series_list.iter().map(|(_, s)| s.len()).max().unwrap_or(0);
    let group = (series_list.len().max(1) as f64) * 26.0 + 14.0;
    let (ml, mt, mb) = (60.0, 30.0, 50.0);
    let h = 200.0;
    let mut svg = Svg::new((ml + tasks.max(1) as f64 * group + 20.0).max(380.0), mt + h + mb);
    svg.text((8.0, 16.0), FONT + 1.0, Anchor::Start, "black", "replay storage after each task (log scale)");
    let max = series_list.iter().flat_map(|(_, s)| s.iter()).copied().max().unwrap_or(1).max(1);
    let decades = (max as f64).log10().ceil().max(1.0);
    let py = |b: u64| mt + h - ((b.max(1) as f64).log10() / decades).clamp(0.0, 1.0) * h;
    for p in 0..=decades as u32 {
        let y = mt + h - f64::from(p) / decades * h;
        svg.line((ml, y), (ml + tasks.max(1) as f64 * group, y), "#eeeeee", "grid");
        svg.text((ml - 4.0, y + 3.0), SMALL, Anchor::End, GREY, &decade_bytes(p));
    }
    for k in 0..tasks {
        let gx = ml + k as f64 * group + 7.0;
        for (i, (name, values)) in series_list.iter().enumerate() {
            let Some(&b) = values.get(k) else { continue };
            let x = gx + i as f64 * 26.0;
            let y = py(b);
            svg.rect((x, y, 22.0, mt + h - y), series(i), "bar", &format!("{name} after task {k}: {b} B"));
            svg.text((x + 11.0, y - 3.0), 7.0, Anchor::Middle, "black", &human_bytes(b));
        }
        svg.text((gx + group / 2.0 - 7.0, mt + h + 12.0), SMALL, Anchor::Middle, GREY, &format!("task {k}"));
    }
    for (i, (name, _)) in series_list.iter().enumerate() {
        let x = 10.0 + i as f64 * 170.0;
        svg.rect((x, mt + h + 28.0, 10.0, 10.0), series(i), "legend", "");
        svg.text((x + 14.0, mt + h + 37.0), SMALL, Anchor::Start, "black", name);
    }
    svg.finish()
}

/// Horizontal bars of durations in seconds, one per named stage.
pub fn time_bars(title: &str, stages: &[(String, f64)]) -> String {
    let label_w = stages.iter().map(|(n, _)| n.chars().count()).max().unwrap_or(4) as f64 * 6.5 + 16.0;
    let (bar_w, row, mt) = (360.0, 20.0, 30.0);
    let mut svg = Svg::new(label_w + bar_w + 90.0, mt + stages.len() as f64 * row + 10.0);
    svg.text((8.0, 16.0), FONT + 1.0, Anchor::Start, "black", title);
    let max = stages.iter().map(|(_, s)| *s).fold(0.0_f64, f64::max);
    let scale = if max > 0.0 { bar_w / max } else { 0.0 };
    for (i, (name, seconds)) in stages.iter().enumerate() {
        let y = mt + i as f64 * row;
        svg.text((label_w - 6.0, y + 13.0), SMALL, Anchor::End, "black", name);
        let w = seconds * scale;
        svg.rect((label_w, y + 2.0, w, row - 5.0), series(0), "bar", &format!("{name}: {seconds:.1} s"));
        svg.text((label_w + w + 4.0, y + 13.0), SMALL, Anchor::Start, GREY, &human_seconds(*seconds));
    }
    svg.finish()
}

/// Bytes in decimal units (as the paper's GB): `512 B`, `4.1 kB`, `3.0 MB`.
pub fn human_bytes(b: u64) -> String {
    const UNITS: [&str; 5] = ["kB", "MB", "GB", "TB", "PB"];
    if b < 1000 {
        return format!("{b} B");
    }
    let mut v = b as f64 / 1000.0;
    let mut unit = 0;
    while v >= 999.95 && unit + 1 < UNITS.len() {
        v /= 1000.0;
        unit += 1;
    }
    format!("{v:.1} {}", UNITS[unit])
}

/// 10^p bytes in decimal units: `1 B`, `100 B`, `10 kB`, `1 GB`.
fn decade_bytes(p: u32) -> String {
    const UNITS: [&str; 6] = ["B", "kB", "MB", "GB", "TB", "PB"];
    let unit = ((p / 3) as usize).min(UNITS.len() - 1);
    format!("{} {}", 10u64.saturating_pow(p - 3 * unit as u32), UNITS[unit])
}

/// Seconds as `42.0 s`, `3 min 5 s`, `2 h 4 min`.
pub fn human_seconds(s: f64) -> String {
    if s < 60.0 {
        format!("{s:.1} s")
    } else if s < 3600.0 {
        let t = s.round() as u64;
        format!("{} min {} s", t / 60, t % 60)
    } else {
        let t = (s / 60.0).round() as u64;
        format!("{} h {} min", t / 60, t % 60)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units() {
        assert_eq!(human_bytes(512), "512 B");
        assert_eq!(human_bytes(4096), "4.1 kB");
        assert_eq!(human_bytes(999_999), "1.0 MB");
        assert_eq!(human_bytes(60_000_000), "60.0 MB");
        assert_eq!(decade_bytes(0), "1 B");
        assert_eq!(decade_bytes(4), "10 kB");
        assert_eq!(decade_bytes(9), "1 GB");
        assert_eq!(human_seconds(42.04), "42.0 s");
        assert_eq!(human_seconds(185.0), "3 min 5 s");
        assert_eq!(human_seconds(7440.0), "2 h 4 min");
    }
}
