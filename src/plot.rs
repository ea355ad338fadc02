//! Maze pictures: walls, start/goal and trajectories over the maze (the style of the paper's Fig. 2).

use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use salt_sim::Maze;
use std::path::{Path, PathBuf};

/// One polyline to draw over the maze.
pub struct Trajectory {
    pub xy: Vec<[f64; 2]>,
    pub color: RGBColor,
    pub label: Option<String>,
}

pub struct MazePlot<'a> {
    pub maze: &'a Maze,
    pub title: String,
    pub trajectories: Vec<Trajectory>,
    pub start: Option<[f64; 2]>,
    pub goal: Option<[f64; 2]>,
    /// Line opacity (many overlapping trajectories read as density).
    pub alpha: f64,
}

/// Render to PNG or SVG, chosen by the file extension.
pub fn render(plot: &MazePlot, out: &Path) -> Result<()> {
    render_png_or_svg(out, (900, 900), |a| draw(a, plot), |a| draw(a, plot))
}

/// Draw into `out` with the backend its extension names (`svg` or `png`, anything else an
/// error), creating its folder. The one drawing function is passed once per backend.
pub fn render_png_or_svg(
    out: &Path,
    size: (u32, u32),
    svg: impl FnOnce(&DrawingArea<SVGBackend, Shift>) -> Result<()>,
    png: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<()>,
) -> Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    match out.extension().and_then(|e| e.to_str()) {
        Some("svg") => svg(&SVGBackend::new(out, size).into_drawing_area()),
        Some("png") => png(&BitMapBackend::new(out, size).into_drawing_area()),
        _ => Err(anyhow!("{}: plot output must end in .png or .svg", out.display())),
    }
    .with_context(|| format!("cannot render {}", out.display()))
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, p: &MazePlot) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("{e:?}");
    root.fill(&WHITE).map_err(err)?;
    let [x0, x1, y0, y1] = p.maze.extent();
    let mut chart = ChartBuilder::on(root)
        .caption(&p.title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    chart.configure_mesh().disable_mesh().x_desc("x").y_desc("y").draw().map_err(err)?;
    let h = p.maze.scale / 2.0;
    let wall = RGBColor(120, 90, 60).filled();
    chart
        .draw_series(p.maze.wall_cells().into_iter().map(|c| {
            let [cx, cy] = p.maze.cell_to_xy(c);
            Rectangle::new([(cx - h, cy - h), (cx + h, cy + h)], wall)
        }))
        .map_err(err)?;
    let mut labelled = std::collections::HashSet::new();
    for t in &p.trajectories {
        let style = t.color.mix(p.alpha).stroke_width(1);
        let series =
            chart.draw_series(std::iter::once(PathElement::new(t.xy.iter().map(|q| (q[0], q[1])).collect::<Vec<_>>(), style))).map_err(err)?;
        if let Some(l) = &t.label {
            if labelled.insert(l.clone()) {
                let c = t.color;
                series.label(l.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
            }
        }
    }
    let r = p.maze.scale * 0.12;
    if let Some([x, y]) = p.start {
        chart
            .draw_series(std::iter::once(Circle::new((x, y), 8, BLUE.filled())))
            .map_err(err)?
            .label("start")
            .legend(|(x, y)| Circle::new((x + 10, y), 5, BLUE.filled()));
    }
    if let Some([x, y]) = p.goal {
        chart
            .draw_series(std::iter::once(Rectangle::new([(x - r, y - r), (x + r, y + r)], RED.filled())))
            .map_err(err)?
            .label("goal")
            .legend(|(x, y)| Rectangle::new([(x + 5, y - 5), (x + 15, y + 5)], RED.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// A palette that cycles through distinguishable colours.
pub fn palette(i: usize) -> RGBColor {
    const P: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(23, 190, 207),
    ];
    P[i % P.len()]
}

/// Learning curves from `metrics.jsonl`: training and validation loss per epoch, and the policy
/// log-likelihood, in two panels. `while_written`: the training may still be appending, so a
/// torn line is skipped.
pub fn learning_curve(jsonl: &Path, out: &Path, while_written: bool) -> Result<()> {
    let rows = epochs(jsonl, while_written)?;
    if rows[0]["val"].get("s_t_loss").is_some() {
        return oposm_curve(&rows, out);
    }
    let train = metric_per_epoch(&rows, &|r| r["train_loss"].as_f64());
    let val = metric_per_epoch(&rows, &|r| r["val_loss"].as_f64());
    let pol = metric_per_epoch(&rows, &|r| r["val"]["policy"].as_f64());
    let panels: Vec<Panel> = vec![
        ("negative ELBO per window", vec![("train", &train, BLUE), ("validation", &val, RED)], None),
        ("validation policy log-likelihood per window", vec![("log-likelihood", &pol, GREEN)], None),
    ];
    render_curves(out, &panels, "epoch")
}

/// An OPOSM training's held-out curves (`salt train --config oposm`'s rows, one a validation):
/// the s_T and action losses per window-step, and the predicted s_T's x-y error in metres.
fn oposm_curve(rows: &[serde_json::Value], out: &Path) -> Result<()> {
    let by_step = |f: &dyn Fn(&serde_json::Value) -> Option<f64>| -> Vec<(f64, f64)> {
        rows.iter().filter_map(|r| Some((r["step"].as_f64()?, f(r)?))).collect()
    };
    let st = by_step(&|r| r["val"]["s_t_loss"].as_f64());
    let act = by_step(&|r| r["val"]["a_loss"].as_f64());
    let xy = by_step(&|r| r["val"]["s_t_xy_error_m"].as_f64());
    let panels: Vec<Panel> = vec![
        ("held-out losses per window-step", vec![("s_T", &st, BLUE), ("action", &act, RED)], None),
        ("held-out x-y error of the predicted s_T (m)", vec![("x-y error", &xy, GREEN)], None),
    ];
    render_curves(out, &panels, "training step")
}

/// Several trainings' validation curves side by side, one colour per run (`(name, metrics.jsonl)`):
/// the policy's log-likelihood and its action error per epoch. The ELBO is left out: its state
/// terms differ between a model with state abstraction and one without (`--raw-state`), so
/// the two runs' losses do not compare.
pub fn compared_learning_curves(runs: &[(String, PathBuf)], out: &Path, while_written: bool) -> Result<()> {
    let mut pol = Vec::with_capacity(runs.len());
    let mut mse = Vec::with_capacity(runs.len());
    for (_, jsonl) in runs {
        let rows = epochs(jsonl, while_written)?;
        pol.push(metric_per_epoch(&rows, &|r| r["val"]["policy"].as_f64()));
        mse.push(metric_per_epoch(&rows, &|r| r["val"]["action_mse"].as_f64()));
    }
    // One series a run, in the run's colour and under its name.
    fn lines<'a>(runs: &'a [(String, PathBuf)], series: &'a [Vec<(f64, f64)>]) -> Vec<Line<'a>> {
        runs.iter().zip(series).enumerate().map(|(i, ((name, _), s))| (name.as_str(), s.as_slice(), palette(i))).collect()
    }
    let panels: Vec<Panel> =
        vec![("validation policy log-likelihood per window", lines(runs, &pol), None), ("validation action MSE", lines(runs, &mse), None)];
    render_curves(out, &panels, "epoch")
}

/// A training's finished epochs, one row each; an error where there is none.
fn epochs(jsonl: &Path, while_written: bool) -> Result<Vec<serde_json::Value>> {
    let rows = read_jsonl(jsonl, while_written)?;
    if rows.is_empty() {
        bail!("{}: no finished epoch yet", jsonl.display());
    }
    Ok(rows)
}

/// `(epoch, value)` for each row that has both.
fn metric_per_epoch(rows: &[serde_json::Value], value: &dyn Fn(&serde_json::Value) -> Option<f64>) -> Vec<(f64, f64)> {
    rows.iter().filter_map(|r| Some((r["epoch"].as_f64()?, value(r)?))).collect()
}

/// One JSON object per non-empty line. `skip_malformed` for a file another process is still
/// appending to, whose last line may be partial.
fn read_jsonl(path: &Path, skip_malformed: bool) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let lines = text.lines().filter(|l| !l.trim().is_empty());
    if skip_malformed {
        return Ok(lines.filter_map(|l| serde_json::from_str(l).ok()).collect());
    }
    lines.map(serde_json::from_str).collect::<std::result::Result<_, _>>().with_context(|| format!("{}: malformed line", path.display()))
}

fn render_curves(out: &Path, panels: &[Panel], x_desc: &str) -> Result<()> {
    draw_curves(&BitMapBackend::new(out, (1100, 450)).into_drawing_area(), panels, x_desc).with_context(|| format!("cannot render {}", out.display()))
}

/// The online run's curves: success rate of recent episodes and the EM loss against online
/// episodes (`online_progress.jsonl`), and where the workers recorded their episodes
/// (`episodes/`), the mean final distance to the goal over consecutive groups of episodes.
pub fn online_curve(run_dir: &Path, out: &Path) -> Result<()> {
    let jsonl = &run_dir.join("online_progress.jsonl");
    let rows = read_jsonl(jsonl, true)?;
    // Progress is written every second, so an episode count repeats while its EM steps run:
    // keep the last row of each count (one point per episode).
    let series = |key: &str, scale: f64| -> Vec<(f64, f64)> {
        let mut pts: Vec<(f64, f64)> = Vec::new();
        for p in rows.iter().filter_map(|r| Some((r["episodes"].as_f64()?, r[key].as_f64()? * scale))).filter(|p| p.1.is_finite()) {
            match pts.last_mut() {
                Some(last) if last.0 == p.0 => *last = p,
                _ => pts.push(p),
            }
        }
        pts
    };
    let success = series("recent_success_rate", 100.0);
    let loss = series("loss", 1.0);
    if success.len() < 2 {
        bail!("{}: fewer than two progress rows", jsonl.display());
    }
    let mut panels: Vec<Panel> = vec![("success rate of recent episodes (%)", vec![("success", &success, GREEN)], Some((0.0, 100.0)))];
    if loss.len() >= 2 {
        panels.push(("negative ELBO per window (mixed batch)", vec![("loss", &loss, BLUE)], None));
    }
    let records = salt_shared::run::read_episode_records(run_dir)?;
    // Records began with the run unless it was resumed from a run that wrote none: they are the
    // latest episodes, so shift them to the run's count.
    let offset = success.last().map_or(0.0, |p| (p.0 - records.len() as f64).max(0.0));
    let distance: Vec<(f64, f64)> =
        group_means(&records.iter().map(|r| r.final_distance).collect::<Vec<_>>(), 20).into_iter().map(|(x, y)| (x + offset, y)).collect();
    if distance.len() >= 2 {
        panels.push(("final distance to goal (mean of 20 episodes)", vec![("distance", &distance, RED)], None));
    }
    render_curves(out, &panels, "online episodes")
}

/// Means of consecutive groups of `group` values, at the number of values seen by each group's
/// end (a last, partial group is dropped).
fn group_means(values: &[f64], group: usize) -> Vec<(f64, f64)> {
    values.chunks_exact(group).enumerate().map(|(i, g)| (((i + 1) * group) as f64, g.iter().sum::<f64>() / group as f64)).collect()
}

/// The corner of the plot area where a legend hides the fewest points: the one whose box (a
/// third of the width, a quarter of the height) holds the fewest.
fn emptiest_corner(series: &[&[(f64, f64)]], x: (f64, f64), y: (f64, f64)) -> SeriesLabelPosition {
    let (w, h) = (x.1 - x.0, y.1 - y.0);
    let in_box = |left: bool, top: bool| {
        let xs = if left { x.0..x.0 + w / 3.0 } else { x.1 - w / 3.0..x.1 };
        let ys = if top { y.1 - h / 4.0..y.1 } else { y.0..y.0 + h / 4.0 };
        series.iter().flat_map(|s| s.iter()).filter(|p| xs.contains(&p.0) && ys.contains(&p.1)).count()
    };
    // Ties go to the first: upper right, plotters' habit for a legend, then the others.
    [
        (false, true, SeriesLabelPosition::UpperRight),
        (true, true, SeriesLabelPosition::UpperLeft),
        (false, false, SeriesLabelPosition::LowerRight),
        (true, false, SeriesLabelPosition::LowerLeft),
    ]
    .into_iter()
    .min_by_key(|&(left, top, _)| in_box(left, top))
    .map_or(SeriesLabelPosition::UpperRight, |c| c.2)
}

/// A named series and its colour.
type Line<'a> = (&'a str, &'a [(f64, f64)], RGBColor);

/// Title, named series, and a fixed y range (or `None` to fit the data).
type Panel<'a> = (&'a str, Vec<Line<'a>>, Option<(f64, f64)>);

fn draw_curves<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, panels: &[Panel], x_desc: &str) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("{e:?}");
    root.fill(&WHITE).map_err(err)?;
    let areas = root.split_evenly((1, panels.len()));
    let range = |pts: &[&[(f64, f64)]]| {
        let all: Vec<(f64, f64)> = pts.iter().flat_map(|p| p.iter().copied()).collect();
        let (x0, x1) = (all.iter().map(|p| p.0).fold(f64::INFINITY, f64::min), all.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max));
        let (y0, y1) = (all.iter().map(|p| p.1).fold(f64::INFINITY, f64::min), all.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max));
        // An empty or flat series still gets a finite, non-empty box (plotters loops on infinite ones).
        let (x0, x1, y0, y1) = if all.is_empty() { (0.0, 1.0, 0.0, 1.0) } else { (x0, x1, y0, y1) };
        let pad = ((y1 - y0) * 0.05).max(1e-3 * y0.abs().max(y1.abs()).max(1.0));
        (x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad))
    };
    for (area, (title, lines, fixed_y)) in areas.iter().zip(panels) {
        let series: Vec<&[(f64, f64)]> = lines.iter().map(|l| l.1).collect();
        let (xr, fitted_y) = range(&series);
        let yr = fixed_y.map_or(fitted_y, |(lo, hi)| lo..hi);
        let mut chart = ChartBuilder::on(area)
            .caption(*title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(xr.clone(), yr.clone())
            .map_err(err)?;
        chart.configure_mesh().x_desc(x_desc).x_label_formatter(&|x| format!("{x:.0}")).draw().map_err(err)?;
        for &(name, pts, color) in lines {
            // Each segment on its own: plotters joins a wide polyline's segments with miters,
            // which at a noisy series' sharp turns reach far outside the panel (plotters #549).
            // The points' circles cover the joints.
            chart
                .draw_series(pts.windows(2).map(|s| PathElement::new(vec![s[0], s[1]], color.stroke_width(2))))
                .map_err(err)?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled()))).map_err(err)?;
        }
        // A lone series is named by the panel's title; a legend would only hide part of it.
        if lines.len() > 1 {
            let corner = emptiest_corner(&series, (xr.start, xr.end), (yr.start, yr.end));
            chart.configure_series_labels().position(corner).background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `panels` drawn into a `w` x `h` RGB buffer.
    fn render(panels: &[Panel], w: u32, h: u32) -> Vec<u8> {
        let mut buf = vec![255u8; (w * h * 3) as usize];
        draw_curves(&BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area(), panels, "x").unwrap();
        buf
    }

    /// Whether pixel (x, y) of a `w`-wide buffer is `c`.
    fn is_colour(buf: &[u8], w: u32, (x, y): (u32, u32), c: RGBColor) -> bool {
        buf[((y * w + x) * 3) as usize..][..3] == [c.0, c.1, c.2]
    }

    /// A noisy curve stays inside its panel. plotters strokes a wide polyline with miter joins,
    /// which at the sharp turns of a noisy series (an online run's loss) shoot spikes far past
    /// the plot area, over the caption and the axis labels.
    #[test]
    fn a_noisy_curve_stays_inside_its_panel() {
        // One panel of the online figure's three.
        let (w, h) = (367u32, 450u32);
        // Sharp turns, nearly vertical steps: the online loss's shape.
        let pts: Vec<(f64, f64)> = (0..320).map(|i| (i as f64, if i % 2 == 0 { 1110.0 } else { 1180.0 } + (i % 7) as f64)).collect();
        let panels: Vec<Panel> = vec![("noisy", vec![("loss", &pts, BLUE)], None)];
        let buf = render(&panels, w, h);
        // The panel's 12-pixel margins above the caption and below the axis labels, where no
        // curve belongs.
        let blue_in_row = |y: u32| (0..w).any(|x| is_colour(&buf, w, (x, y), BLUE));
        let outside: Vec<u32> = (0..12).chain(h - 12..h).filter(|&y| blue_in_row(y)).collect();
        assert!(outside.is_empty(), "the curve reaches rows {outside:?}, outside its panel");
    }

    /// Several series' legend goes where the curves are not: a falling loss leaves the upper
    /// right empty, a rising likelihood the upper left, curves along the top the bottom.
    #[test]
    fn a_legend_goes_to_the_emptiest_corner() {
        let line = |y0: f64, y1: f64| -> Vec<(f64, f64)> { (0..=50).map(|i| (i as f64, y0 + (y1 - y0) * i as f64 / 50.0)).collect() };
        let pick = |a: &[(f64, f64)], b: &[(f64, f64)]| format!("{:?}", emptiest_corner(&[a, b], (0.0, 50.0), (0.0, 10.0)));
        let (falling, falling2) = (line(10.0, 0.0), line(9.0, 1.0));
        assert_eq!(pick(&falling, &falling2), format!("{:?}", SeriesLabelPosition::UpperRight));
        let (rising, rising2) = (line(0.0, 10.0), line(1.0, 9.0));
        assert_eq!(pick(&rising, &rising2), format!("{:?}", SeriesLabelPosition::UpperLeft));
        let (top, top2) = (line(9.5, 9.5), line(9.0, 9.0));
        assert_eq!(pick(&top, &top2), format!("{:?}", SeriesLabelPosition::LowerRight));
    }

    /// A panel's only series is drawn whole: no legend box covers it. The curve runs along the
    /// top of the panel and back along the bottom, through all four corners, so that a legend
    /// anywhere plotters or `emptiest_corner` would put one hides part of it.
    #[test]
    fn a_lone_curve_is_not_hidden_behind_a_legend() {
        let (w, h) = (367u32, 450u32);
        let pts: Vec<(f64, f64)> = (0..=100).map(|i| (i as f64, 10.0)).chain((0..=100).rev().map(|i| (i as f64, 0.0))).collect();
        let panels: Vec<Panel> = vec![("top and bottom", vec![("distance", &pts, RED)], None)];
        let buf = render(&panels, w, h);
        let red = |x: u32, y: u32| is_colour(&buf, w, (x, y), RED);
        let reds_in_row = |y: u32| (0..w).filter(|&x| red(x, y)).count();
        // The two flat parts: the rows with the most red in the top and the bottom half.
        let top = (0..h / 2).max_by_key(|&y| reds_in_row(y)).unwrap();
        let bottom = (h / 2..h).max_by_key(|&y| reds_in_row(y)).unwrap();
        for row in [top, bottom] {
            let cols: Vec<u32> = (0..w).filter(|&x| red(x, row)).collect();
            let (first, last) = (cols[0], *cols.last().unwrap());
            let gaps: Vec<u32> = (first..=last).filter(|&x| !(row.saturating_sub(2)..=row + 2).any(|y| red(x, y))).collect();
            assert!(last - first > w / 2, "the curve's row {row} spans columns {first}-{last} only");
            assert!(gaps.is_empty(), "the curve's row {row} is hidden in columns {gaps:?}");
        }
    }
}
