//! `salt results`: evaluation folders side by side, as a markdown table (or JSON), a bar chart
//! of success rates with their 95% intervals, and a scatter of what the score model predicted for
//! each trial's executed skills against what happened. It reads each folder's `eval.json` and
//! `trials.jsonl` without changing them, so it can report an evaluation that is still running.

use crate::plot::{palette, render_png_or_svg};
use anyhow::{anyhow, bail, Result};
use clap::Args;
use plotters::prelude::*;
use salt_planner::trial_log::read_folder;
use salt_planner::{EvalSettings, MethodSummary};
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct ResultsArgs {
    /// Evaluation folders (`salt eval --out`), finished or still running.
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Print JSON instead of the markdown table.
    #[arg(long)]
    pub json: bool,
    /// Also draw the success rates with their 95% intervals (.png or .svg).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Also draw, per trial, the distance to the goal the score model predicted for the executed
    /// skills against the distance the agent was at (.png or .svg): how far each method's choices
    /// were what the model promised.
    #[arg(long)]
    pub plan_plot: Option<PathBuf>,
}

/// One method of one evaluation folder.
#[derive(Serialize)]
pub struct ResultRow {
    pub folder: String,
    pub env: String,
    pub success_radius: f64,
    /// The episode length where the evaluation set one (OPOSM's protocol: 2,000 steps).
    pub max_steps: Option<usize>,
    /// "population x iterations, elite, horizon, precision" for planning methods.
    pub planner: Option<String>,
    pub checkpoint_sha256: Option<String>,
    #[serde(flatten)]
    pub summary: MethodSummary,
}

pub fn rows(dirs: &[PathBuf]) -> Result<Vec<ResultRow>> {
    let mut out = Vec::new();
    for dir in dirs {
        let (settings, records) = read_folder(dir)?;
        for &method in &settings.methods {
            let recs: Vec<_> = records.iter().filter(|r| r.method == method).cloned().collect();
            out.push(row(dir, &settings, MethodSummary::of(method, &recs)));
        }
    }
    Ok(out)
}

fn row(dir: &Path, s: &EvalSettings, summary: MethodSummary) -> ResultRow {
    let plans = matches!(summary.method, salt_planner::Method::Salt | salt_planner::Method::Oposm);
    let c = &s.cem;
    // OPOSM's planner: the same CEM numbers, and how often it replans.
    let oposm = s
        .oposm
        .as_ref()
        .filter(|_| summary.method == salt_planner::Method::Oposm)
        .map_or(String::new(), |o| format!(", replan every {}", o.replan_every));
    ResultRow {
        folder: dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned()),
        env: s.env.clone(),
        success_radius: s.success_radius,
        max_steps: s.max_episode_steps,
        // The trials' own products: a resumed evaluation may mix them.
        planner: plans.then(|| {
            let products = summary.products().unwrap_or_else(|| s.matmul.to_string());
            format!("CEM {}x{}, elite {}, L {}{oposm}, {products}", c.population, c.iterations, c.elite_fraction, c.horizon)
        }),
        checkpoint_sha256: if summary.method == salt_planner::Method::Bc { s.bc_checkpoint_sha256.clone() } else { s.checkpoint_sha256.clone() },
        summary,
    }
}

pub fn results_cmd(a: ResultsArgs) -> Result<()> {
    let rows = rows(&a.dirs)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        print!("{}", markdown(&rows));
    }
    if let Some(out) = &a.plot {
        plot(&rows, out)?;
        eprintln!("wrote {}", out.display());
    }
    if let Some(out) = &a.plan_plot {
        plan_plot(&plan_points(&a.dirs)?, out)?;
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}

/// One method of one folder: its trials' (predicted, realised) mean distances to go.
struct PlanPoints {
    label: String,
    points: Vec<(f64, f64)>,
}

fn plan_points(dirs: &[PathBuf]) -> Result<Vec<PlanPoints>> {
    let mut out = Vec::new();
    for dir in dirs {
        let (settings, records) = read_folder(dir)?;
        for &method in &settings.methods {
            let points: Vec<(f64, f64)> = records
                .iter()
                .filter(|r| r.method == method)
                .filter_map(|r| r.plan_check.map(|c| (c.predicted_distance, c.realised_distance)))
                .collect();
            if !points.is_empty() {
                let folder = dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned());
                out.push(PlanPoints { label: format!("{folder} {method} ({} trials)", points.len()), points });
            }
        }
    }
    if out.is_empty() {
        bail!(
            "no trial in {} has a plan check (the score model's prediction for the executed skills, which SALT's methods record)",
            dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    Ok(out)
}

/// A scatter per method over the diagonal: above it, the ant ended farther from the goal than
/// the score model predicted for the skills it executed.
fn plan_plot(sets: &[PlanPoints], out: &Path) -> Result<()> {
    render_png_or_svg(out, (800, 720), |a| draw_plan(a, sets), |a| draw_plan(a, sets))
}

fn draw_plan<DB: DrawingBackend>(root: &DrawingArea<DB, plotters::coord::Shift>, sets: &[PlanPoints]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("{e:?}");
    root.fill(&WHITE).map_err(err)?;
    let top = sets.iter().flat_map(|s| s.points.iter().map(|&(p, r)| p.max(r))).fold(1.0f64, f64::max) * 1.05;
    let bottom = sets.iter().flat_map(|s| s.points.iter().map(|&(p, r)| p.min(r))).fold(0.0f64, f64::min);
    let mut chart = ChartBuilder::on(root)
        .caption("score model's prediction against the outcome, per trial", ("sans-serif", 20))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(bottom..top, bottom..top)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("predicted distance to the goal after the executed skills (m, mean)")
        .y_desc("realised distance (m, mean)")
        .draw()
        .map_err(err)?;
    chart.draw_series([PathElement::new(vec![(bottom, bottom), (top, top)], BLACK.mix(0.5).stroke_width(1))]).map_err(err)?;
    for (i, set) in sets.iter().enumerate() {
        let color = palette(i);
        chart
            .draw_series(set.points.iter().map(|&(p, r)| Circle::new((p, r), 3, color.mix(0.7).filled())))
            .map_err(err)?
            .label(set.label.as_str())
            .legend(move |(x, y)| Circle::new((x + 8, y), 4, color.filled()));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

pub fn markdown(rows: &[ResultRow]) -> String {
    let mut s =
        String::from("| evaluation | method | trials | success | 95% CI | mean final distance (m) | env, radius, steps | planner | model sha256 |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let m = &r.summary;
        // A method that has not finished a trial yet (the next in a running evaluation) has no
        // rate: a 0.0% there would read as a measured failure.
        let measured = if m.trials == 0 {
            "- | - | -".to_string()
        } else {
            format!(
                "{:.1}% | {:.1}-{:.1}% | {:.2} +- {:.2}",
                100.0 * m.success_rate,
                100.0 * m.ci_low,
                100.0 * m.ci_high,
                m.mean_final_distance,
                m.final_distance_se
            )
        };
        s.push_str(&format!(
            "| {} | {} | {} | {measured} | {}, {:?}{} | {} | {} |\n",
            r.folder,
            m.method,
            m.trials,
            r.env,
            r.success_radius,
            r.max_steps.map_or(String::new(), |n| format!(", {n} steps")),
            r.planner.as_deref().unwrap_or("-"),
            r.checkpoint_sha256.as_deref().map_or("-", |h| &h[..h.len().min(12)]),
        ));
    }
    s
}

/// Horizontal bars: each row's success rate, with its 95% Wilson interval as a whisker.
fn plot(rows: &[ResultRow], out: &Path) -> Result<()> {
    if rows.is_empty() {
        bail!("no evaluations to plot");
    }
    let labels: Vec<String> = rows.iter().map(bar_label).collect();
    // Labels go in a column left of the bars, sized to the longest, so no bar or whisker (up
    // to 100%) can push its label off the image.
    let label_px = LABEL_CHAR_PX * labels.iter().map(|l| l.chars().count()).max().unwrap_or(0) as u32 + 16;
    let size = (label_px + 640, 120 + 48 * rows.len() as u32);
    render_png_or_svg(out, size, |a| draw(a, rows, &labels, label_px), |a| draw(a, rows, &labels, label_px))
}

/// Average width of a character of the 15-point label font, in pixels (generous, so that
/// labels are not clipped).
const LABEL_CHAR_PX: u32 = 8;

fn bar_label(r: &ResultRow) -> String {
    let m = &r.summary;
    if m.trials == 0 {
        format!("{} {}: no trial finished yet", r.folder, m.method)
    } else {
        format!("{} {}: {}/{} ({:.1}%)", r.folder, m.method, m.successes, m.trials, 100.0 * m.success_rate)
    }
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, plotters::coord::Shift>, rows: &[ResultRow], labels: &[String], label_px: u32) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("{e:?}");
    root.fill(&WHITE).map_err(err)?;
    let n = rows.len();
    // The y axis counts tenths of a row (an integer axis, so that it can carry one label per
    // row): row i is centred at y = 10 (n - 1 - i), so the first row is on top.
    let centre = |i: usize| 10 * (n - 1 - i) as i32;
    let row_of = |y: i32| usize::try_from(y / 10).ok().and_then(|k| n.checked_sub(1 + k));
    let mut chart = ChartBuilder::on(root)
        .caption("success rate (95% Wilson interval)", ("sans-serif", 20))
        .margin(16)
        .x_label_area_size(36)
        .y_label_area_size(label_px)
        .build_cartesian_2d(0.0f64..100.0, (-5..10 * n as i32 - 5).with_key_points((0..n).map(centre).collect()))
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .x_labels(6)
        .x_label_formatter(&|x| format!("{x:.0}%"))
        .y_label_formatter(&|y| row_of(*y).map_or_else(String::new, |i| labels[i].clone()))
        .y_label_style(("sans-serif", 15))
        .draw()
        .map_err(err)?;
    for (i, r) in rows.iter().enumerate() {
        let m = &r.summary;
        if m.trials == 0 {
            continue;
        }
        let y = centre(i);
        let (p, lo, hi) = (100.0 * m.success_rate, 100.0 * m.ci_low, 100.0 * m.ci_high);
        chart.draw_series([Rectangle::new([(0.0, y - 3), (p, y + 3)], palette(i).mix(0.7).filled())]).map_err(err)?;
        chart.draw_series([PathElement::new(vec![(lo, y), (hi, y)], BLACK.stroke_width(2))]).map_err(err)?;
        for x in [lo, hi] {
            chart.draw_series([PathElement::new(vec![(x, y - 2), (x, y + 2)], BLACK.stroke_width(2))]).map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}
