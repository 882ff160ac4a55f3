//! The one SVG writer: grouped bars (linear or log scale), lines with points and a
//! histogram, each a [`Chart`]; [`stack`] puts several in one file. Hand-written: a few
//! rectangles and polylines need no plotting crate, and SVG text needs no font metrics on
//! the machine.

use std::fmt::Write;

const COLORS: [&str; 6] = ["#4477aa", "#ee6677", "#228833", "#ccbb44", "#66ccee", "#aa3377"];

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// One chart: its size and its SVG elements (without the document around them).
#[derive(Debug, Clone)]
pub struct Chart {
    pub width: f64,
    pub height: f64,
    body: String,
}

impl Chart {
    fn new(width: f64, height: f64, title: &str) -> Self {
        let body = format!(
            "<rect width=\"{width}\" height=\"{height}\" fill=\"white\"/>\n<text x=\"16\" y=\"22\" font-size=\"15\">{}</text>\n",
            esc(title)
        );
        Self { width, height, body }
    }

    /// The chart as a whole SVG document.
    pub fn svg(&self) -> String {
        stack(std::slice::from_ref(self))
    }
}

impl std::fmt::Display for Chart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.svg())
    }
}

/// Charts one above the other in one SVG document.
pub fn stack(charts: &[Chart]) -> String {
    let w = charts.iter().map(|c| c.width).fold(0.0, f64::max);
    let h: f64 = charts.iter().map(|c| c.height).sum();
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n"
    );
    let mut y = 0.0;
    for c in charts {
        let _ = writeln!(s, "<svg y=\"{y}\" width=\"{}\" height=\"{}\">\n{}</svg>", c.width, c.height, c.body);
        y += c.height;
    }
    s.push_str("</svg>\n");
    s
}

/// Grouped horizontal bars: one group per label, one bar per series.
pub fn bars(title: &str, unit: &str, labels: &[String], series: &[(&str, Vec<f64>)], log: bool) -> Chart {
    let bar_h = 12.0;
    let group_h = bar_h * series.len() as f64 + 10.0;
    let (x0, y0, pw) = (230.0, 56.0, 560.0);
    let h = y0 + group_h * labels.len() as f64 + 40.0;
    let mut c = Chart::new(900.0, h, title);
    let s = &mut c.body;
    let vmax = series.iter().flat_map(|(_, v)| v.iter().cloned()).filter(|v| v.is_finite()).fold(1e-9, f64::max);
    let vmin = series
        .iter()
        .flat_map(|(_, v)| v.iter().cloned())
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold(f64::INFINITY, f64::min);
    let (lo, hi) = if log {
        ((vmin.max(1e-9)).log10().floor(), vmax.log10().ceil().max(vmin.log10().floor() + 1.0))
    } else {
        (0.0, vmax * 1.05)
    };
    let scale = |v: f64| -> f64 {
        if !v.is_finite() || v <= 0.0 {
            return 0.0;
        }
        let f = if log { (v.log10() - lo) / (hi - lo) } else { v / hi };
        pw * f.clamp(0.0, 1.0)
    };
    for (k, (name, _)) in series.iter().enumerate() {
        let _ = writeln!(
            s,
            "<rect x=\"{}\" y=\"32\" width=\"10\" height=\"10\" fill=\"{}\"/><text x=\"{}\" y=\"41\">{}</text>",
            x0 + 170.0 * k as f64,
            COLORS[k % COLORS.len()],
            x0 + 14.0 + 170.0 * k as f64,
            esc(name)
        );
    }
    for (i, label) in labels.iter().enumerate() {
        let gy = y0 + group_h * i as f64;
        let _ = writeln!(
            s,
            "<text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>",
            x0 - 8.0,
            gy + group_h / 2.0,
            esc(label)
        );
        for (k, (_, vals)) in series.iter().enumerate() {
            let v = vals.get(i).copied().unwrap_or(f64::NAN);
            let y = gy + bar_h * k as f64;
            let _ = writeln!(
                s,
                "<rect x=\"{x0}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{}\"/><text x=\"{:.1}\" y=\"{:.1}\" font-size=\"10\">{}</text>",
                scale(v),
                bar_h - 2.0,
                COLORS[k % COLORS.len()],
                x0 + scale(v) + 4.0,
                y + bar_h - 3.0,
                if v.is_finite() { format!("{v:.3} {unit}") } else { "n/a".into() }
            );
        }
    }
    let axis = if log { format!("log scale, {unit}, 10^{lo} .. 10^{hi}") } else { format!("{unit}, 0 .. {hi:.3}") };
    let _ = writeln!(s, "<text x=\"{x0}\" y=\"{:.1}\" fill=\"#555\">{}</text>", h - 12.0, esc(&axis));
    c
}

/// Lines with points: one polyline per series over shared x values.
pub fn lines(title: &str, xlabel: &str, ylabel: &str, xs: &[f64], series: &[(&str, Vec<f64>)]) -> Chart {
    let (w, h) = (820.0, 460.0);
    let (x0, y0, pw, ph) = (80.0, 60.0, 680.0, 320.0);
    let mut chart = Chart::new(w, h, title);
    let s = &mut chart.body;
    let xmax = xs.iter().cloned().fold(1e-9, f64::max);
    let xmin = xs.iter().cloned().fold(f64::INFINITY, f64::min).min(0.0);
    let finite = || series.iter().flat_map(|(_, v)| v.iter().cloned()).filter(|v| v.is_finite());
    let ymax = finite().fold(1e-9, f64::max) * 1.1;
    // Zero stays on the axis unless the values go below it (a log-likelihood can).
    let ymin = finite().fold(0.0, f64::min) * 1.1;
    let px = |x: f64| x0 + pw * (x - xmin) / (xmax - xmin).max(1e-12);
    let py = |y: f64| y0 + ph - ph * ((y - ymin) / (ymax - ymin));
    let _ = writeln!(
        s,
        "<line x1=\"{x0}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/><line x1=\"{x0}\" y1=\"{y0}\" x2=\"{x0}\" y2=\"{}\" stroke=\"black\"/>",
        y0 + ph,
        x0 + pw,
        y0 + ph,
        y0 + ph
    );
    for t in 0..=4 {
        let yv = ymin + (ymax - ymin) * t as f64 / 4.0;
        let _ = writeln!(
            s,
            "<text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\" font-size=\"10\">{yv:.2}</text>",
            x0 - 6.0,
            py(yv) + 4.0
        );
    }
    // At most about a dozen x labels, however many points.
    let every = xs.len().div_ceil(12).max(1);
    for x in xs.iter().step_by(every) {
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\" font-size=\"10\">{x}</text>",
            px(*x),
            y0 + ph + 14.0
        );
    }
    let _ = writeln!(
        s,
        "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{}</text><text x=\"16\" y=\"{}\" >{}</text>",
        x0 + pw / 2.0,
        y0 + ph + 32.0,
        esc(xlabel),
        y0 - 10.0,
        esc(ylabel)
    );
    // Legend entries 200 px apart, three to a row beyond four series.
    let per_row = if series.len() > 4 { 3 } else { 4 };
    for (k, (name, ys)) in series.iter().enumerate() {
        let c = COLORS[k % COLORS.len()];
        let pts: Vec<String> = xs
            .iter()
            .zip(ys)
            .filter(|(_, y)| y.is_finite())
            .map(|(x, y)| format!("{:.1},{:.1}", px(*x), py(*y)))
            .collect();
        let _ = writeln!(s, "<polyline points=\"{}\" fill=\"none\" stroke=\"{c}\" stroke-width=\"2\"/>", pts.join(" "));
        for p in &pts {
            let (a, b) = p.split_once(',').unwrap_or(("0", "0"));
            let _ = writeln!(s, "<circle cx=\"{a}\" cy=\"{b}\" r=\"3\" fill=\"{c}\"/>");
        }
        let _ = writeln!(
            s,
            "<rect x=\"{}\" y=\"{}\" width=\"10\" height=\"10\" fill=\"{c}\"/><text x=\"{}\" y=\"{}\">{}</text>",
            x0 + 200.0 * (k % per_row) as f64,
            28 + 14 * (k / per_row),
            x0 + 14.0 + 200.0 * (k % per_row) as f64,
            37 + 14 * (k / per_row),
            esc(name)
        );
    }
    chart
}

/// A histogram of `values` in `bins` equal bins between their least and greatest value.
pub fn histogram(title: &str, unit: &str, values: &[f64], bins: usize) -> Chart {
    let (x0, y0, pw, ph) = (60.0, 50.0, 800.0, 200.0);
    let mut chart = Chart::new(900.0, 290.0, title);
    let s = &mut chart.body;
    let vals: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if vals.is_empty() || bins == 0 {
        let _ = writeln!(s, "<text x=\"{x0}\" y=\"{}\">no values</text>", y0 + 20.0);
        return chart;
    }
    let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let span = (hi - lo).max(1e-6);
    let mut counts = vec![0usize; bins];
    for v in &vals {
        counts[(((v - lo) / span) * bins as f64).min(bins as f64 - 1.0) as usize] += 1;
    }
    let cmax = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    let bw = pw / bins as f64;
    for (i, n) in counts.iter().enumerate() {
        let bh = ph * *n as f64 / cmax;
        let _ = writeln!(
            s,
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"{}\"/>",
            x0 + i as f64 * bw,
            y0 + ph - bh,
            (bw - 1.0).max(0.5),
            COLORS[0]
        );
    }
    let _ = writeln!(
        s,
        "<line x1=\"{x0}\" y1=\"{0}\" x2=\"{1}\" y2=\"{0}\" stroke=\"black\"/>\n<text x=\"{x0}\" y=\"{2}\">{lo:.3} {unit}</text>\n<text x=\"{1}\" y=\"{2}\" text-anchor=\"end\">{hi:.3} {unit}</text>\n<text x=\"{3}\" y=\"{4}\">{5} values, tallest bin {cmax}</text>",
        y0 + ph,
        x0 + pw,
        y0 + ph + 14.0,
        x0 + pw - 200.0,
        y0 + 12.0,
        vals.len()
    );
    chart
}

/// A heat map: one row per label, one column per label, each cell shaded by its value in
/// [0, 1] (white to the first colour) and printed as a percentage.
pub fn heatmap(title: &str, rows: &[String], cols: &[String], values: &[Vec<f64>]) -> Chart {
    let (x0, y0, cw, ch) = (230.0, 56.0, 64.0, 22.0);
    let mut chart =
        Chart::new((x0 + cw * cols.len() as f64 + 20.0).max(420.0), y0 + ch * rows.len() as f64 + 20.0, title);
    let s = &mut chart.body;
    for (j, c) in cols.iter().enumerate() {
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{}</text>",
            x0 + cw * (j as f64 + 0.5),
            y0 - 8.0,
            esc(c)
        );
    }
    for (i, r) in rows.iter().enumerate() {
        let y = y0 + ch * i as f64;
        let _ = writeln!(s, "<text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>", x0 - 8.0, y + ch - 7.0, esc(r));
        for j in 0..cols.len() {
            let v = values.get(i).and_then(|row| row.get(j)).copied().unwrap_or(f64::NAN);
            let (fill, text) = if v.is_finite() {
                let v = v.clamp(0.0, 1.0);
                // From white to #4477aa (68, 119, 170).
                let mix = |c: f64| (255.0 - (255.0 - c) * v).round() as u8;
                (format!("#{:02x}{:02x}{:02x}", mix(68.0), mix(119.0), mix(170.0)), format!("{:.0}%", 100.0 * v))
            } else {
                ("#eeeeee".to_string(), "n/a".to_string())
            };
            let x = x0 + cw * j as f64;
            let ink = if v.is_finite() && v > 0.55 { "white" } else { "black" };
            let _ = writeln!(
                s,
                "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{fill}\" stroke=\"white\"/><text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" fill=\"{ink}\">{text}</text>",
                cw,
                ch,
                x + cw / 2.0,
                y + ch - 7.0
            );
        }
    }
    chart
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_heat_map_has_a_cell_per_value_shaded_by_it() {
        let rows = vec!["a<b".to_string(), "c".to_string()];
        let cols = vec!["e0".to_string(), "e1".to_string()];
        let svg = heatmap("t", &rows, &cols, &[vec![1.0, 0.0], vec![0.25, f64::NAN]]).svg();
        assert_eq!(svg.matches("<rect x=").count(), 4);
        assert!(svg.contains("a&lt;b"));
        assert!(svg.contains("fill=\"#4477aa\"") && svg.contains(">100%<"), "1 is the full colour");
        assert!(svg.contains("fill=\"#ffffff\"") && svg.contains(">0%<"), "0 is white");
        assert!(svg.contains(">25%<") && svg.contains(">n/a<"));
    }
}
