//! The report's figures with plotters, as SVG and PNG. Text is laid out (and rasterised for
//! PNG) with ab_glyph from a TrueType font found on the system: `CARI_FONT`, or DejaVu Sans,
//! which `scripts/setup.sh` installs. Without a font the plots are skipped with a warning
//! (the tables are still written).

use super::{Cell, Row, mean_std};
use crate::error::{Error, Result};
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

const SIZE: (u32, u32) = (900, 560);

/// One colour per method, stable across plots.
fn colour(method: &str) -> RGBColor {
    match method {
        "bcq" => RGBColor(120, 120, 120),
        "dara" => RGBColor(140, 86, 75),
        "bmil" => RGBColor(148, 103, 189),
        "cabi" => RGBColor(44, 160, 44),
        "romi" => RGBColor(31, 119, 180),
        "fomi" => RGBColor(255, 127, 14),
        "cari" => RGBColor(214, 39, 40),
        _ => RGBColor(23, 190, 207),
    }
}

/// Registers a system font once; false when none is found.
#[doc(hidden)]
pub fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| {
        let mut candidates: Vec<String> = std::env::var("CARI_FONT").into_iter().collect();
        candidates.extend(
            [
                "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/TTF/DejaVuSans.ttf",
                "/usr/share/fonts/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
            ]
            .map(String::from),
        );
        for c in candidates {
            if let Ok(bytes) = std::fs::read(&c) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        tracing::warn!("report: no TrueType font found (set CARI_FONT or install fonts-dejavu-core); skipping plots");
        false
    })
}

fn perr(e: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("plot: {e}"))
}

/// Draws with `draw` to `<stem>.svg` and, when a font is available, `<stem>.png`.
fn both(
    stem: &Path,
    draw: impl Fn(DrawingArea<SVGBackend, Shift>) -> Result<()>,
    png: impl Fn(DrawingArea<BitMapBackend, Shift>) -> Result<()>,
) -> Result<()> {
    if let Some(p) = stem.parent() {
        std::fs::create_dir_all(p).map_err(|e| Error::io(p, e))?;
    }
    // plotters lays out text with the registered font in both backends.
    if !font_ready() {
        return Ok(());
    }
    // Appended, not `with_extension`: a stem may hold dots (`…@src-torso_mass_x1.5-…`).
    let with = |ext: &str| {
        let mut s = stem.as_os_str().to_owned();
        s.push(format!(".{ext}"));
        std::path::PathBuf::from(s)
    };
    draw(SVGBackend::new(&with("svg"), SIZE).into_drawing_area())?;
    let mut rgb = vec![0u8; SIZE.0 as usize * SIZE.1 as usize * 3];
    png(BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area())?;
    write_png(&with("png"), &rgb)
}

/// An 8-bit RGB image of `SIZE` to `path`, through a temp file so a failed write leaves none.
fn write_png(path: &Path, rgb: &[u8]) -> Result<()> {
    let tmp = path.with_file_name(format!(".{}.tmp", path.file_name().unwrap_or_default().to_string_lossy()));
    let encode = || -> std::result::Result<(), png::EncodingError> {
        let file = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
        let mut enc = png::Encoder::new(file, SIZE.0, SIZE.1);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        // Plots are flat colour: per-row adaptive filters and the best deflate keep them as
        // small as plotters' own encoder made them.
        enc.set_adaptive_filter(png::AdaptiveFilterType::Adaptive);
        enc.set_compression(png::Compression::Best);
        let mut w = enc.write_header()?;
        w.write_image_data(rgb)?;
        w.finish()
    };
    encode().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        match e {
            png::EncodingError::IoError(io) => Error::io(path, io),
            e => perr(format!("{}: {e}", path.display())),
        }
    })?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Mean ± std of the normalized score per evaluation step over seeds.
fn band(cells: &[&Cell]) -> Vec<(f64, f64, f64)> {
    let mut by: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for c in cells {
        for (s, v) in &c.curve {
            by.entry(*s).or_default().push(*v);
        }
    }
    by.into_iter()
        .map(|(s, v)| {
            let (m, sd) = mean_std(&v);
            (s as f64, m, sd)
        })
        .collect()
}

/// The legend every figure uses (upper left, translucent), then the drawing is flushed.
fn legend_and_present<'a, DB: DrawingBackend + 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    root: &DrawingArea<DB, Shift>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.3))
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(perr)?;
    root.present().map_err(perr)
}

type Series = Vec<(String, Vec<(f64, f64, f64)>)>;

/// Lines with ±std bands; `marks` are dashed verticals (trained dynamics) and `levels` dashed
/// horizontals, `(method, score)`, in that method's colour.
fn draw_lines<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    xlabel: &str,
    series: &Series,
    marks: &[f64],
    levels: &[(String, f64)],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(perr)?;
    let pts = series.iter().flat_map(|s| s.1.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for (x, m, s) in pts {
        x0 = x0.min(*x);
        x1 = x1.max(*x);
        y0 = y0.min(m - s);
        y1 = y1.max(m + s);
    }
    if !x0.is_finite() {
        return Ok(());
    }
    for (_, y) in levels {
        y0 = y0.min(*y);
        y1 = y1.max(*y);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.08).max(1.0);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(42)
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(perr)?;
    chart
        .configure_mesh()
        .x_desc(xlabel)
        .y_desc("D4RL normalized score")
        // Steps and horizons read as integers; mass factors (a range under 5) need decimals.
        .x_label_formatter(&|x| if x1 - x0 < 5.0 { format!("{x:.2}") } else { format!("{x:.0}") })
        .y_label_formatter(&|y| format!("{y:.0}"))
        .light_line_style(WHITE)
        .draw()
        .map_err(perr)?;
    // Dashed verticals at the x values the agents trained on (robustness plots), one legend entry.
    let grey = BLACK.mix(0.45);
    for (i, x) in marks.iter().filter(|x| (x0..=x1).contains(*x)).enumerate() {
        let line = [(*x, y0 - pad), (*x, y1 + pad)];
        let drawn = chart.draw_series(DashedLineSeries::new(line, 6, 5, grey.stroke_width(1))).map_err(perr)?;
        if i == 0 {
            drawn
                .label("trained dynamics")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], grey.stroke_width(1)));
        }
    }
    // Dashed horizontals at reference scores (the paper's), each in its method's colour. One
    // legend entry says what the dashes are; each method's own entry names its value, so the
    // legend takes one row per method and one more, not two per method.
    for (i, (method, y)) in levels.iter().enumerate() {
        let c = colour(method);
        let drawn =
            chart.draw_series(DashedLineSeries::new([(x0, *y), (x1, *y)], 8, 6, c.stroke_width(1))).map_err(perr)?;
        if i == 0 {
            drawn
                .label("dashed: the paper's score")
                .legend(move |(x, y)| DashedPathElement::new(vec![(x, y), (x + 18, y)], 4, 3, grey.stroke_width(1)));
        }
    }
    for (name, pts) in series {
        let c = colour(name.split(['@', ' ']).next().unwrap_or(name));
        let mut upper: Vec<(f64, f64)> = pts.iter().map(|(x, m, s)| (*x, m + s)).collect();
        let lower: Vec<(f64, f64)> = pts.iter().rev().map(|(x, m, s)| (*x, m - s)).collect();
        upper.extend(lower);
        chart.draw_series(std::iter::once(Polygon::new(upper, c.mix(0.15)))).map_err(perr)?;
        chart
            .draw_series(LineSeries::new(pts.iter().map(|(x, m, _)| (*x, *m)), c.stroke_width(2)))
            .map_err(perr)?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
    }
    legend_and_present(&mut chart, &root)
}

/// `curves/<variant><suffix>.{svg,png}`: one line per method (mean over seeds) with a ±std band.
pub fn curves(cells: &[Cell], variants: &[String], methods: &[&str], out: &Path, suffix: &str) -> Result<()> {
    for v in variants {
        let of_v: Vec<&Cell> = cells.iter().filter(|c| &c.variant == v && c.tag.is_none()).collect();
        // Imported cells have scores but no curve: each line says how many seeds it averages.
        let with_curve = of_v.iter().filter(|c| !c.curve.is_empty()).count();
        // The paper's score of each method drawn, so a reader sees whether a curve heads there;
        // its legend entry carries that value beside its seed count.
        let mut series: Series = Vec::new();
        let mut levels: Vec<(String, f64)> = Vec::new();
        for m in methods {
            let cs: Vec<&Cell> = of_v.iter().copied().filter(|c| c.method == *m && !c.curve.is_empty()).collect();
            if cs.is_empty() {
                continue;
            }
            let paper = super::paper_score(v, m).map(|(p, _)| p);
            let label = match paper {
                Some(p) => format!("{m} (n={}; paper {p:.1})", cs.len()),
                None => format!("{m} (n={})", cs.len()),
            };
            series.push((label, band(&cs)));
            levels.extend(paper.map(|p| (m.to_string(), p)));
        }
        let title = if with_curve < of_v.len() {
            format!("{v}: learning curves, {with_curve} of {} cells (the rest imported without one)", of_v.len())
        } else {
            format!("{v}: learning curves (target dynamics)")
        };
        both(
            &out.join("curves").join(format!("{v}{suffix}")),
            |a| draw_lines(a, &title, "gradient steps", &series, &[], &levels),
            |a| draw_lines(a, &title, "gradient steps", &series, &[], &levels),
        )?;
    }
    Ok(())
}

fn draw_bars<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    rows: &[Row],
    variants: &[String],
    methods: &[&str],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(perr)?;
    let ymax = rows
        .iter()
        .map(|r| r.reported_mean + r.reported_std)
        .chain(rows.iter().filter_map(|r| r.paper_mean))
        .fold(1.0f64, f64::max);
    let ymin = rows.iter().map(|r| r.reported_mean - r.reported_std).fold(0.0f64, f64::min);
    let nv = variants.len().max(1) as f64;
    let nm = methods.len().max(1) as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            if rows.iter().any(|r| r.reported_best) {
                "Table 1: normalized score as the paper reports it (bars: ours ± std; dots: paper)"
            } else {
                "Table 1: final normalized score (bars: ours ± std; dots: paper)"
            },
            ("sans-serif", 20),
        )
        .margin(14)
        .x_label_area_size(70)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..nv, ymin..ymax * 1.1)
        .map_err(perr)?;
    let labels: Vec<String> = variants.to_vec();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(variants.len() * 2 + 1)
        .x_label_formatter(&|x| {
            let i = (*x - 0.5).round();
            if (x - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < labels.len() {
                labels[i as usize].replace("walker2d", "w2d").replace("hopper", "hop").replace("medium", "med")
            } else {
                String::new()
            }
        })
        .y_desc("D4RL normalized score")
        .y_label_formatter(&|y| format!("{y:.0}"))
        .light_line_style(WHITE)
        .draw()
        .map_err(perr)?;
    let w = 0.8 / nm;
    for (mi, m) in methods.iter().enumerate() {
        let c = colour(m);
        let mut first = true;
        for (vi, v) in variants.iter().enumerate() {
            let Some(r) = rows.iter().find(|r| &r.variant == v && r.method == *m) else { continue };
            let x = vi as f64 + 0.1 + w * mi as f64;
            let bar = chart
                .draw_series(std::iter::once(Rectangle::new([(x, 0.0), (x + w * 0.9, r.reported_mean)], c.filled())))
                .map_err(perr)?;
            if first {
                bar.label(m.to_string())
                    .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
                first = false;
            }
            let xc = x + w * 0.45;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(xc, r.reported_mean - r.reported_std), (xc, r.reported_mean + r.reported_std)],
                    BLACK.stroke_width(1),
                )))
                .map_err(perr)?;
            if let Some(p) = r.paper_mean {
                chart.draw_series(std::iter::once(Circle::new((xc, p), 3, BLACK.filled()))).map_err(perr)?;
            }
        }
    }
    legend_and_present(&mut chart, &root)
}

/// `table1<suffix>.{svg,png}`: grouped bars of the headline score (as the paper reports it) per
/// variant and method.
pub fn bars(rows: &[Row], variants: &[String], methods: &[&str], out: &Path, suffix: &str) -> Result<()> {
    if rows.is_empty() {
        return Ok(());
    }
    both(
        &out.join(format!("table1{suffix}")),
        |a| draw_bars(a, rows, variants, methods),
        |a| draw_bars(a, rows, variants, methods),
    )
}

/// The rollout-horizon ablation (paper Figure 5, walker2d-medium there): for each variant with
/// cells tagged `h<N>` (`cari study --horizons`), one line per method over N (final score, mean
/// ± std over seeds) in `ablation-horizon-<variant><suffix>`. Returns a markdown table per
/// variant, or an empty string when there are no such cells.
pub fn ablation(cells: &[Cell], out: &Path, suffix: &str) -> Result<String> {
    // variant -> method -> horizon -> final scores
    let mut by: BTreeMap<&str, BTreeMap<&str, BTreeMap<u64, Vec<f64>>>> = BTreeMap::new();
    for c in cells {
        let Some(h) = c.tag.as_deref().and_then(|t| t.strip_prefix('h')).and_then(|h| h.parse::<u64>().ok()) else {
            continue;
        };
        by.entry(&c.variant).or_default().entry(&c.method).or_default().entry(h).or_default().push(c.final_score);
    }
    let mut md = String::new();
    for (variant, methods) in &by {
        let series: Series = methods
            .iter()
            .map(|(m, hs)| {
                let points = hs
                    .iter()
                    .map(|(h, v)| {
                        let (mm, s) = mean_std(v);
                        (*h as f64, mm, s)
                    })
                    .collect();
                (m.to_string(), points)
            })
            .collect();
        let title = format!("{variant}: final score vs rollout horizon");
        let file = format!("ablation-horizon-{variant}{suffix}");
        both(
            &out.join(&file),
            |a| draw_lines(a, &title, "rollout horizon", &series, &[], &[]),
            |a| draw_lines(a, &title, "rollout horizon", &series, &[], &[]),
        )?;
        let hs: std::collections::BTreeSet<u64> = methods.values().flat_map(|m| m.keys().copied()).collect();
        md.push_str(&format!(
            "{variant}, final score (mean ± std over seeds; one seed: its score):\n\n| method | {} |\n|---|{}\n",
            hs.iter().map(|h| format!("h={h}")).collect::<Vec<_>>().join(" | "),
            "---|".repeat(hs.len())
        ));
        for (m, v) in methods {
            let row: Vec<String> = hs
                .iter()
                .map(|h| {
                    v.get(h).map_or("–".into(), |x| {
                        let (a, b) = mean_std(x);
                        super::fmt_ms(a, b, x.len())
                    })
                })
                .collect();
            md.push_str(&format!("| {m} | {} |\n", row.join(" | ")));
        }
        md.push_str(&format!("\nPlot: `{file}.png|svg`.\n\n"));
    }
    Ok(md)
}

/// `robustness/<variant>-<body>[@<tag>]<suffix>.{svg,png}`: the normalized score against the
/// body's mass factor, one line per method (mean ± std over seeds), a dashed vertical at each
/// dynamics the agents trained on: ×1 for one-source cells, and for cells trained on several
/// source dynamics (`src-…` tags, one plot per source set) their shifts too, so every point
/// off a vertical is held out.
pub fn robustness(cells: &[Cell], variants: &[String], methods: &[&str], out: &Path, suffix: &str) -> Result<()> {
    let mut tags: Vec<Option<&str>> = cells
        .iter()
        .filter(|c| !c.robustness.is_empty())
        .map(|c| c.tag.as_deref())
        .filter(|t| t.is_none_or(|t| t.starts_with("src-")))
        .collect();
    tags.sort_unstable();
    tags.dedup();
    for tag in &tags {
        // A source set's cells are not Table 1 rows: their variants and methods are their own.
        let of_tag: Vec<&Cell> = cells.iter().filter(|c| c.tag.as_deref() == *tag).collect();
        let (vs, ms): (Vec<String>, Vec<&str>) = match tag {
            None => (variants.to_vec(), methods.to_vec()),
            Some(_) => {
                let mut vs: Vec<String> = of_tag.iter().map(|c| c.variant.clone()).collect();
                vs.sort_unstable();
                vs.dedup();
                let mut ms: Vec<&str> = methods.to_vec();
                for c in &of_tag {
                    if !ms.contains(&c.method.as_str()) {
                        ms.push(&c.method);
                    }
                }
                (vs, ms)
            }
        };
        for v in &vs {
            let of_v: Vec<&Cell> = of_tag.iter().copied().filter(|c| &c.variant == v).collect();
            robustness_of(&of_v, v, *tag, &ms, out, suffix)?;
        }
    }
    Ok(())
}

/// One variant's robustness plots for one source set (`tag`: `None` for one-source cells).
fn robustness_of(of_v: &[&Cell], v: &str, tag: Option<&str>, methods: &[&str], out: &Path, suffix: &str) -> Result<()> {
    let bodies: std::collections::BTreeSet<&str> = of_v
        .iter()
        .flat_map(|c| c.robustness.iter().map(|r| r.body.as_str()))
        .filter(|b| !matches!(*b, "original" | "several"))
        .collect();
    for body in bodies {
        // A body's curve: its own points and the original dynamics as its x1.
        let on_curve = |r: &&crate::data::parquet::RobustnessRow| r.body == body || r.body == "original";
        let mut marks: Vec<f64> = of_v
            .iter()
            .flat_map(|c| c.robustness.iter())
            .filter(on_curve)
            .filter(|r| tag.map_or(r.dynamics == "original", |t| super::trained_on(t, &r.dynamics)))
            .map(|r| r.factor)
            .collect();
        marks.sort_by(f64::total_cmp);
        marks.dedup();
        let series: Series = methods
            .iter()
            .filter_map(|m| {
                let cs: Vec<&Cell> =
                    of_v.iter().copied().filter(|c| c.method == *m && !c.robustness.is_empty()).collect();
                let mut by: BTreeMap<u64, (f64, Vec<f64>)> = BTreeMap::new();
                for c in &cs {
                    for r in c.robustness.iter().filter(on_curve) {
                        by.entry(r.factor.to_bits()).or_insert((r.factor, vec![])).1.push(r.normalized_score);
                    }
                }
                let mut pts: Vec<(f64, f64, f64)> = by
                    .into_values()
                    .map(|(f, v)| {
                        let (m, sd) = mean_std(&v);
                        (f, m, sd)
                    })
                    .collect();
                pts.sort_by(|a, b| a.0.total_cmp(&b.0));
                (!cs.is_empty()).then(|| (format!("{m} (n={})", cs.len()), pts))
            })
            .collect();
        let what = if body == "all" { "every body's mass".to_string() } else { format!("{body} mass") };
        let at: Vec<String> = marks.iter().map(|f| format!("x{f}")).collect();
        let title = match tag {
            None => format!("{v}: score against {what} (trained at x1)"),
            Some(_) => format!("{v}: score against {what} (trained at {}; the rest held out)", at.join(", ")),
        };
        let x = format!("{what} factor");
        let stem = match tag {
            None => format!("{v}-{body}{suffix}"),
            Some(t) => format!("{v}-{body}@{t}{suffix}"),
        };
        both(
            &out.join("robustness").join(stem),
            |a| draw_lines(a, &title, &x, &series, &marks, &[]),
            |a| draw_lines(a, &title, &x, &series, &marks, &[]),
        )?;
    }
    Ok(())
}
