//! The run report (`dmpel-learn report`): finished runs' `results.json` → `report.md`
//! with hand-written SVG figures.
//!
//! | module | what it is |
//! |---|---|
//! | [`results`] | the `results.json` loader and its checks (the serde types are [`crate::results`]'s, shared with the learner) |
//! | [`plots`] | the figures: success matrix, learning curves, expert activation (also the last router's routing of every task), coefficient trajectory, storage, wall time |
//! | [`svg`] | a small SVG writer |
//!
//! Output: `OUT/report.md` and `OUT/plots/` (one folder per run, `stages.svg`). Every
//! input is read and checked and every figure rendered before anything is written; the
//! plots folder is written under a temporary name and swapped in by renames, `report.md`
//! is renamed over the old one. A `report.md` or `plots/` that this module did not write
//! is never replaced (an error instead); other files in `OUT` are left alone.

pub mod plots;
pub mod results;
pub mod svg;

use std::fmt::Write as _;
use std::io::{Read as _, Write as _};
use std::path::{Path, PathBuf};

pub use results::{load_run, Params, Results, Run, Seconds, Selection, SelectionSource, Trajectory, FORMAT};

use crate::learn::method::Method;
use crate::metrics::Metrics;
use crate::results::Failures;

use plots::{human_bytes, human_seconds};

/// The first line of every `report.md` this module writes; an existing `report.md`
/// without it is not replaced.
pub const REPORT_MARK: &str = "<!-- written by dmpel report";
/// The file inside `plots/` that marks it as this module's.
pub const PLOTS_MARK: &str = ".dmpel-report";

/// Errors of the report: each names the file and, for bad content, the field.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("no runs given")]
    NoRuns,
    #[error("cannot read {}: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    /// Bad content: `field` is a path into the JSON (`selection.success[1]`), `.` for the whole file.
    #[error("{}", field_message(path, field, msg))]
    Field { path: PathBuf, field: String, msg: String },
    #[error("cannot write {}: {source}", path.display())]
    Write { path: PathBuf, source: std::io::Error },
    #[error("refusing to replace {}: it was not written by dmpel report; hint: choose another output directory", path.display())]
    NotOurs { path: PathBuf },
}

fn field_message(path: &Path, field: &str, msg: &str) -> String {
    if field.is_empty() || field == "." {
        format!("{}: {msg}", path.display())
    } else {
        format!("{}: {field}: {msg}", path.display())
    }
}

/// Writes `out_dir/report.md` (and `out_dir/plots/`) for the runs given (run directories
/// or `results.json` files) and an optional stages file (a JSON object
/// `{"stage name": seconds}` from the main job). Returns the path of `report.md`.
pub fn write_report(runs: &[PathBuf], stages: Option<&Path>, out_dir: &Path) -> Result<PathBuf, ReportError> {
    if runs.is_empty() {
        return Err(ReportError::NoRuns);
    }
    let loaded = runs.iter().map(|p| load_run(p)).collect::<Result<Vec<Run>, _>>()?;
    let stages = stages.map(|p| results::read_json::<Seconds>(p).map(|s| (p.to_path_buf(), s))).transpose()?;
    let (markdown, files) = render(&loaded, stages.as_ref().map(|(p, s)| (p.as_path(), s)));
    write_output(out_dir, &markdown, &files)
}

/// The report's Markdown and its figures (path under `plots/`, SVG text).
pub fn render(runs: &[Run], stages: Option<(&Path, &Seconds)>) -> (String, Vec<(PathBuf, String)>) {
    let mut md = String::new();
    let mut files: Vec<(PathBuf, String)> = Vec::new();
    let _ = writeln!(md, "{REPORT_MARK} {}; replaced on the next run -->", env!("CARGO_PKG_VERSION"));
    let _ = writeln!(md, "# dmpel run report\n");
    let _ = writeln!(
        md,
        "{} run{}. Metrics as METHOD.md §6 defines them: e\\*\\_K is the earliest best epoch on the \
         selection set; S(K,K) is that checkpoint's success on the report set (disjoint initial \
         states); FWT and AUC use the full selection curve held at S(K,K) from e\\*\\_K on (not the \
         public release's counter of improving epochs); NBT averages S(K,K) − S(l,K) over l > K, the \
         last task counting 0 in the mean over κ tasks; Final SR is the mean of the last row. \
         Multitask runs have Final SR only.\n",
        runs.len(),
        if runs.len() == 1 { "" } else { "s" }
    );

    let slugs: Vec<String> = runs.iter().enumerate().map(|(i, r)| slug(i, r.results.method)).collect();
    let mut suites: Vec<&str> = Vec::new();
    for r in runs {
        if !suites.contains(&r.results.suite.as_str()) {
            suites.push(&r.results.suite);
        }
    }
    for suite in suites {
        let members: Vec<usize> = (0..runs.len()).filter(|&i| runs[i].results.suite == suite).collect();
        let title = if members.len() > 1 { "comparison" } else { "summary" };
        let _ = writeln!(md, "## {suite}: {title}\n");
        comparison_table(&mut md, runs, &members);
    }

    if let Some((path, stages)) = stages {
        let _ = writeln!(md, "## Main job: wall time per stage\n");
        let _ = writeln!(md, "From `{}`; total {}.\n", path.display(), human_seconds(stages.total()));
        if !stages.0.is_empty() {
            files.push((
                PathBuf::from("stages.svg"),
                plots::time_bars("wall time per stage of the main job", &stages.0),
            ));
            let _ = writeln!(md, "![wall time per stage](plots/stages.svg)\n");
            let _ = writeln!(md, "| stage | wall time | seconds |\n|---|---|---|");
            for (name, s) in &stages.0 {
                let _ = writeln!(md, "| {} | {} | {s:.1} |", cell_text(name), human_seconds(*s));
            }
            let _ = writeln!(md);
        }
    }

    for (i, run) in runs.iter().enumerate() {
        run_section(&mut md, &mut files, i, run, &slugs[i]);
    }
    (md, files)
}

fn comparison_table(md: &mut String, runs: &[Run], members: &[usize]) {
    let _ = writeln!(
        md,
        "| run | method | tasks | FWT | NBT | AUC | Final SR | episodes per task: report (selection) | trainable params | coef. replay | ER storage (20%) | wall time |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut no_curves = false;
    let mut no_eval = false;
    for &i in members {
        let run = &runs[i];
        let r = &run.results;
        let [fwt, nbt, auc, final_sr] = metric_cells(run.metrics.as_ref());
        // FWT and AUC need the closed-loop selection curves S(K,K,e)
        let curveless = run.metrics.is_some() && !run.is_multitask() && r.selection.success.is_none();
        no_curves |= curveless;
        no_eval |= run.metrics.is_none();
        let mark = if curveless { " †" } else { "" };
        let tasks = if run.is_partial() {
            format!("{} of {} (partial)", run.finished, r.tasks.len())
        } else {
            r.tasks.len().to_string()
        };
        let selection = r.selection.episodes.map_or("—".into(), |e| e.to_string());
        let _ = writeln!(
            md,
            "| {} | {} | {tasks} | {fwt}{mark} | {nbt} | {auc}{mark} | {final_sr} | {} ({selection}) | {} | {} | {} | {} |",
            i + 1,
            cell_text(r.method.name()),
            r.report_episodes.map_or("—".into(), |e| e.to_string()),
            r.params.trainable.last().map_or("—".into(), u64::to_string),
            r.replay_bytes.as_ref().and_then(|b| b.last()).map_or("—".into(), |&b| human_bytes(b)),
            r.er_bytes.as_ref().and_then(|b| b.last()).map_or("—".into(), |&b| human_bytes(b)),
            human_seconds(r.wall_s.total()),
        );
    }
    let _ = writeln!(md);
    if no_curves {
        let _ = writeln!(
            md,
            "† selection by held-out NLL or the last epoch: no closed-loop selection curves S(K,K,e), so no FWT or AUC.\n"
        );
    }
    if no_eval {
        let _ = writeln!(md, "Runs without a closed-loop evaluator (no `matrix`) have no success metrics.\n");
    }
    let _ = writeln!(
        md,
        "Trainable params and storage are after the last finished task; wall time is the sum of the run's `wall_s`.\n"
    );
}

/// What a reader of a method's numbers must know about it: which variant ran, whether it
/// was given the task id at evaluation.
fn method_note(method: Method) -> Option<&'static str> {
    match method {
        Method::Tail => Some(
            "TAIL with per-task LoRA sets in fusion, state encoder and head (the paper's TAIL, with full \
             per-task copies of them, is `tail-paper`); given the task id at evaluation",
        ),
        Method::TailPaper => Some(
            "TAIL as the paper defines it (full per-task copies of fusion, state encoder and head); given \
             the task id at evaluation",
        ),
        Method::Packnet => Some("given the task id at evaluation (task i runs with the weights of tasks ≤ i)"),
        Method::Iscil => Some("not given the task id: each step's skill is the nearest K-means prototype's"),
        Method::L2m => Some(
            "not given the task id: each step's modulator (of a pool of 30, rank 8, in vision and temporal) \
             is the one whose key is most similar to the state-history query; the activation figure is \
             the share of a task's windows retrieving each modulator",
        ),
        Method::Dmpel
        | Method::SeqftFull
        | Method::SeqftFrozen
        | Method::SeqftLora
        | Method::Er
        | Method::Ewc
        | Method::Multitask => None,
    }
}

fn run_section(md: &mut String, files: &mut Vec<(PathBuf, String)>, index: usize, run: &Run, slug: &str) {
    let r = &run.results;
    let sel = &r.selection;
    let dir = PathBuf::from(slug);
    let link = |name: &str| format!("plots/{slug}/{name}");
    let _ = writeln!(md, "## Run {}: {} on {}\n", index + 1, cell_text(r.method.name()), cell_text(&r.suite));
    let _ = writeln!(md, "- results: `{}`", run.path.display());
    if run.is_partial() {
        let _ = writeln!(
            md,
            "- tasks: {} of {} finished (partial run: metrics cover the finished tasks)",
            run.finished,
            r.tasks.len()
        );
    } else {
        let _ = writeln!(md, "- tasks: {}", r.tasks.len());
    }
    if let Some(note) = method_note(r.method) {
        let _ = writeln!(md, "- method: {note}");
    }
    let epochs: Vec<String> = sel.epochs.iter().map(u32::to_string).collect();
    let episodes = match sel.episodes {
        Some(e) => format!("{e} episodes per task and evaluated epoch"),
        None => "no simulator episodes".to_string(),
    };
    let _ = writeln!(
        md,
        "- selection: {} (`{}`), {episodes}, epochs {}",
        sel.source.describe(),
        sel.source.name(),
        epochs.join(", ")
    );
    if run.is_multitask() {
        let chosen = sel.chosen.first().and_then(|&c| sel.epochs.get(c)).map_or("—".into(), u32::to_string);
        let _ = writeln!(md, "- chosen epoch (earliest best of the run's own selection curve): {chosen}");
    }
    match r.report_episodes {
        Some(e) => {
            let _ = writeln!(md, "- report set: {e} episodes per task");
        }
        None => {
            let _ = writeln!(md, "- report set: not evaluated (no closed-loop evaluator)");
        }
    }
    let [fwt, nbt, auc, final_sr] = metric_cells(run.metrics.as_ref());
    let _ = writeln!(md, "- FWT {fwt} · NBT {nbt} · AUC {auc} · Final SR {final_sr}\n");

    // Per-task table.
    let last = r.matrix.last().map(Vec::as_slice).unwrap_or(&[]);
    let nll = sel.nll.as_deref();
    let nll_head = if nll.is_some() { " held-out NLL at e* |" } else { "" };
    // how the last row's failed report episodes ended, where the evaluator said
    let last_failures: Option<&Vec<Option<Failures>>> = r.failures.as_ref().and_then(|f| f.last());
    let fail_head = if last_failures.is_some() { " failed at S(last,K) |" } else { "" };
    let _ = writeln!(
        md,
        "| K | task id | task | e* (epoch) |{nll_head} S(K,K) | S(last,K) |{fail_head} trainable params |"
    );
    let _ = writeln!(
        md,
        "|---|---|---|---|{}---|---|{}---|",
        if nll.is_some() { "---|" } else { "" },
        if last_failures.is_some() { "---|" } else { "" }
    );
    let rows = if run.is_multitask() { r.tasks.len() } else { run.finished };
    for k in 0..rows {
        let chosen = if run.is_multitask() { None } else { sel.chosen.get(k) };
        let e_star = chosen.and_then(|&c| sel.epochs.get(c)).map_or("—".into(), u32::to_string);
        let s_kk = if run.is_multitask() { None } else { r.matrix.get(k).and_then(|row| row.get(k)) };
        let nll_cell = match nll {
            Some(curves) => {
                let at = sel.chosen.get(k).and_then(|&c| curves.get(k).and_then(|curve| curve.get(c)));
                format!(" {} |", at.map_or("—".into(), |v| format!("{v:.3}")))
            }
            None => String::new(),
        };
        let fail_cell = match last_failures {
            Some(row) => format!(" {} |", row.get(k).copied().flatten().map_or("—".into(), |f| f.describe())),
            None => String::new(),
        };
        let _ = writeln!(
            md,
            "| {k} | {} | {} | {e_star} |{nll_cell} {} | {} |{fail_cell} {} |",
            r.task_ids.get(k).map_or("—".into(), u32::to_string),
            r.tasks.get(k).map_or("—".into(), |t| cell_text(t)),
            s_kk.map_or("—".into(), |v| format!("{v:.3}")),
            last.get(k).map_or("—".into(), |v| format!("{v:.3}")),
            if run.is_multitask() {
                "—".into()
            } else {
                r.params.trainable.get(k).map_or("—".into(), u64::to_string)
            },
        );
    }
    let _ = writeln!(md);

    if !r.matrix.is_empty() {
        files.push((dir.join("matrix.svg"), plots::matrix_heatmap(&r.matrix, run.is_multitask())));
        let _ = writeln!(md, "### Success matrix\n\n![success matrix]({})\n", link("matrix.svg"));
    }

    if let Some(success) = &sel.success {
        // S(K,K) from e* on; without a report evaluation, the curve alone
        let held: Vec<f64> = if run.is_multitask() || r.matrix.is_empty() {
            Vec::new()
        } else {
            (0..run.finished).map(|k| r.matrix[k][k]).collect()
        };
        let titles: Vec<String> = if run.is_multitask() {
            vec!["all tasks (multitask)".to_string()]
        } else {
            (0..run.finished).map(|k| format!("task {k}")).collect()
        };
        let curves =
            plots::Curves { epochs: &sel.epochs, success, chosen: &sel.chosen, held_at: &held, titles: &titles };
        files.push((dir.join("curves.svg"), plots::learning_curves(&curves)));
        let _ = writeln!(md, "### Learning curves (selection set)\n\n![learning curves]({})\n", link("curves.svg"));
    }

    let names = r.submodules.as_deref().unwrap_or(&[]);
    if let Some(activation) = &r.activation {
        files.push((dir.join("activation.svg"), plots::activation_panels(names, activation)));
        let _ =
            writeln!(md, "### Expert activation per sub-module\n\n![expert activation]({})\n", link("activation.svg"));
    }
    if let Some(routing) = &r.routing {
        files.push((dir.join("routing.svg"), plots::activation_panels(names, routing)));
        let own = match routing_summary(routing) {
            [earlier, Some(own), later] => {
                let mean = |c: Option<f64>| c.map_or("—".to_string(), |c| format!("{c:.3}"));
                format!(
                    " Mean coefficient over tasks and sub-modules: on the task's own expert {own:.3}, on experts \
                     added before it {}, on experts added after it {} (near 0: later tasks' experts stay out of \
                     the task).",
                    mean(earlier),
                    mean(later)
                )
            }
            _ => String::new(),
        };
        let _ = writeln!(
            md,
            "### Routing after the last task\n\nThe router as saved after the last finished task (after its coefficient \
             replay): its mean coefficient per expert on each task's replay samples (rows: tasks; expert l was added \
             at task l).{own}\n\n![routing]({})\n",
            link("routing.svg")
        );
    }
    if let Some(t) = &r.trajectory {
        let id = r.task_ids.get(t.task).map_or("—".into(), u32::to_string);
        let name = r.tasks.get(t.task).map_or(String::new(), |n| format!(": {n}"));
        let caption = format!(
            "router coefficients over one episode: task K = {} (suite task {id}{name}), initial state {}",
            t.task, t.init_state
        );
        files.push((dir.join("trajectory.svg"), plots::trajectory_lines(names, &t.coefficients, &caption)));
        let _ = writeln!(
            md,
            "### Coefficient trajectory\n\n{}.\n\n![coefficient trajectory]({})\n",
            cell_text(&caption),
            link("trajectory.svg")
        );
    }

    let _ = writeln!(md, "### Parameters and storage\n");
    let trainable = r.params.trainable.last().copied().unwrap_or(0);
    let share = if r.params.total > 0 { 100.0 * trainable as f64 / r.params.total as f64 } else { 0.0 };
    let _ = writeln!(
        md,
        "Trainable parameters for the last finished task: {trainable} of {} ({share:.2}%).\n",
        r.params.total
    );
    if let Some(experts) = &r.experts {
        let per: Vec<String> = names
            .iter()
            .zip(experts.last().map(Vec::as_slice).unwrap_or(&[]))
            .map(|(n, d)| format!("{n} {d}"))
            .collect();
        let _ = writeln!(md, "Experts per sub-module after the last task: {}.\n", per.join(", "));
    }
    if let Some(&bytes) = r.storage_bytes.as_ref().and_then(|b| b.last()) {
        let _ = writeln!(md, "Stored beyond the weights after the last task: {}.\n", human_bytes(bytes));
    }
    if r.replay_bytes.is_some() || r.er_bytes.is_some() {
        files.push((dir.join("storage.svg"), plots::storage_bars(r.replay_bytes.as_deref(), r.er_bytes.as_deref())));
        let _ = writeln!(md, "![storage]({})\n", link("storage.svg"));
    }

    let _ = writeln!(md, "### Wall time\n\nTotal {}.\n", human_seconds(r.wall_s.total()));
    if !r.wall_s.0.is_empty() {
        files.push((dir.join("wall.svg"), plots::time_bars("wall time per stage of this run", &r.wall_s.0)));
        let _ = writeln!(md, "![wall time]({})\n", link("wall.svg"));
    }
}

/// FWT, NBT, AUC, Final SR to three decimals, "—" where undefined (no closed-loop
/// evaluation: all four).
fn metric_cells(m: Option<&Metrics>) -> [String; 4] {
    [opt3(m.and_then(|m| m.fwt)), opt3(m.and_then(|m| m.nbt)), opt3(m.and_then(|m| m.auc)), opt3(m.map(|m| m.final_sr))]
}

fn opt3(v: Option<f64>) -> String {
    v.map_or("—".into(), |v| format!("{v:.3}"))
}

/// Text safe inside a Markdown table cell.
fn cell_text(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

/// `run-01-dmpel`: the run's folder under `plots/`.
fn slug(index: usize, method: Method) -> String {
    format!("run-{:02}-{}", index + 1, method.name())
}

fn write_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Write { path: path.to_path_buf(), source }
}

/// Writes the report into `out_dir`: every file first under a temporary name, then
/// renames. Returns the path of `report.md`.
fn write_output(out_dir: &Path, markdown: &str, files: &[(PathBuf, String)]) -> Result<PathBuf, ReportError> {
    std::fs::create_dir_all(out_dir).map_err(write_err(out_dir))?;
    let report = out_dir.join("report.md");
    let plots_dir = out_dir.join("plots");
    if report.exists() && !starts_with_mark(&report)? {
        return Err(ReportError::NotOurs { path: report });
    }
    if plots_dir.exists() && !plots_dir.join(PLOTS_MARK).is_file() {
        return Err(ReportError::NotOurs { path: plots_dir });
    }

    // Everything that can fail on content or space happens here, under temporary names
    // (removed on error when the temporaries drop).
    let tmp = crate::atomic::temp_dir(out_dir, ".plots.tmp-", "").map_err(write_err(out_dir))?;
    for (rel, text) in files {
        let path = tmp.path().join(rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(write_err(parent))?;
        }
        std::fs::write(&path, text).map_err(write_err(&path))?;
    }
    let mark = tmp.path().join(PLOTS_MARK);
    std::fs::write(&mark, format!("plots of dmpel report {}\n", env!("CARGO_PKG_VERSION")))
        .map_err(write_err(&mark))?;
    let mut md = crate::atomic::temp_file(out_dir, ".report.md.tmp-", "").map_err(write_err(out_dir))?;
    md.write_all(markdown.as_bytes()).and_then(|_| md.as_file().sync_all()).map_err(write_err(md.path()))?;

    // The swap: old plots aside, new plots in, report.md over the old one, old plots removed.
    let old = if plots_dir.exists() {
        let aside = crate::atomic::temp_dir(out_dir, ".plots.old-", "").map_err(write_err(out_dir))?;
        let (aside, _lock) = aside.keep();
        if let Err(source) = std::fs::rename(&plots_dir, &aside) {
            let _ = std::fs::remove_dir(&aside);
            return Err(ReportError::Write { path: plots_dir, source });
        }
        Some(aside)
    } else {
        None
    };
    let (new, _new_lock) = tmp.keep();
    if let Err(source) = std::fs::rename(&new, &plots_dir) {
        if let Some(old) = &old {
            let _ = std::fs::rename(old, &plots_dir);
        }
        let _ = std::fs::remove_dir_all(&new);
        return Err(ReportError::Write { path: plots_dir, source });
    }
    md.persist(&report).map_err(|e| ReportError::Write { path: report.clone(), source: e.error })?;
    if let Some(old) = old {
        std::fs::remove_dir_all(&old).map_err(write_err(&old))?;
    }
    Ok(report)
}

fn starts_with_mark(path: &Path) -> Result<bool, ReportError> {
    let mut head = Vec::with_capacity(REPORT_MARK.len());
    std::fs::File::open(path)
        .and_then(|f| f.take(REPORT_MARK.len() as u64).read_to_end(&mut head))
        .map_err(|source| ReportError::Read { path: path.to_path_buf(), source })?;
    Ok(head == REPORT_MARK.as_bytes())
}

/// Mean coefficients of a routing table by where the expert sits relative to the task
/// of the row: `(earlier, own, later)` over every (task l, sub-module, expert j) entry
/// with j < l, j = l and j > l (expert j was added at task j). None for a class without
/// entries; rows shorter than their task's index (renumbered by pruning) are skipped.
fn routing_summary(routing: &[Vec<Vec<f64>>]) -> [Option<f64>; 3] {
    let mut acc = [(0.0, 0usize); 3];
    for (l, per_module) in routing.iter().enumerate() {
        for row in per_module.iter().filter(|row| row.len() > l) {
            for (j, &c) in row.iter().enumerate() {
                let class = &mut acc[(j.cmp(&l) as i8 + 1) as usize];
                class.0 += c;
                class.1 += 1;
            }
        }
    }
    acc.map(|(sum, n)| (n > 0).then(|| sum / n as f64))
}

#[cfg(test)]
mod tests {
    use super::routing_summary;

    #[test]
    fn routing_summary_splits_coefficients_by_the_experts_age_relative_to_the_task() {
        // two sub-modules, two tasks, two experts: task 0's rows give expert 1 (added
        // later) 0.1 and 0.3; task 1's give expert 0 (earlier) 0.5 and 1.5
        let routing = vec![vec![vec![1.0, 0.1], vec![2.0, 0.3]], vec![vec![0.5, 1.0], vec![1.5, 0.4]]];
        let [earlier, own, later] = routing_summary(&routing);
        let close = |a: Option<f64>, b: f64| a.is_some_and(|a| (a - b).abs() < 1e-12);
        assert!(close(earlier, 1.0) && close(own, (1.0 + 2.0 + 1.0 + 0.4) / 4.0) && close(later, 0.2));
        // one task: no later or earlier experts; rows shorter than their task's index skip
        assert_eq!(routing_summary(&[vec![vec![1.5]]]), [None, Some(1.5), None]);
        assert_eq!(routing_summary(&[vec![], vec![vec![1.0]]]), [None, None, None]);
    }
}
