//! `pd report`'s library side: reads every cell result under a results
//! folder, sets each experiment's table beside the paper's numbers for the
//! same cell, says which of the paper's claims held here, and draws the
//! plots (guidance ablation, λ sweep, the denoising process) as PNGs.
//!
//! A table entry is the mean over the suite's test tasks, then mean ±
//! population std over seeds, of the return and of the normalised score
//! 100·(R − R_random)/(R_expert − R_random) (the few-shot data's returns).
//!
//! Its prose (headings, the paragraphs that explain the tables, the
//! claims) is in `templates/*.md`, filled by [`crate::template::fill`];
//! the tables' rows are built here.

use std::collections::BTreeMap;
use std::fmt::{Display, Write as _};
use std::path::{Path, PathBuf};

use pd_data::Quality;
use pd_model::{GeneratorKind, Guidance};
use pd_sim::Suite;
use plotters::prelude::*;

use crate::HarnessError;
use crate::evaluate::{mean_std, median};
use crate::experiment::{CellResult, Experiment, Method, checkpoint_digest};
use crate::template::{Template, fill, template};

// The report's prose, in the order it comes: `templates/*.md` (see
// [`crate::template`] for how they are written).
const REPORT: Template = template!("report.md");
const STALE: Template = template!("stale.md");
const STALE_CELLS: Template = template!("stale-cells.md");
const BUDGET: Template = template!("budget.md");
const TABLE1: Template = template!("table1.md");
const TABLE1_LEFT_OUT: Template = template!("table1-left-out.md");
const TABLE1_MISSING: Template = template!("table1-missing.md");
const TABLE1_CLAIMS: Template = template!("table1-claims.md");
const TABLE1_PEFT: Template = template!("table1-peft.md");
const TABLE1_MEASURED: Template = template!("table1-measured.md");
const TABLE1_STEERED: Template = template!("table1-steered.md");
const TABLE1_FT_FULL: Template = template!("table1-ft-full.md");
const TABLE1_EXPERT_PROMPTS: Template = template!("table1-expert-prompts.md");
const TABLE1_SUITE: Template = template!("table1-suite.md");
const PROBE: Template = template!("probe.md");
const TABLE2: Template = template!("table2.md");
const TABLE2_CLAIM: Template = template!("table2-claim.md");
const TABLE2_BEFORE_INIT: Template = template!("table2-before-init.md");
const GUIDANCE: Template = template!("guidance.md");
const GUIDANCE_SHARES: Template = template!("guidance-shares.md");
const GUIDANCE_PLOT: Template = template!("guidance-plot.md");
const UPDATES: Template = template!("updates.md");
const OOD: Template = template!("ood.md");
const OOD_FEW_SHOT: Template = template!("ood-few-shot.md");
const OOD_ZERO_SHOT: Template = template!("ood-zero-shot.md");
const LAMBDA: Template = template!("lambda.md");
const LAMBDA_BEST: Template = template!("lambda-best.md");
const LAMBDA_PLOT: Template = template!("lambda-plot.md");
const GENERATOR: Template = template!("generator.md");
const PROMPT_LENGTH: Template = template!("prompt-length.md");
const TUNING_LENGTH: Template = template!("tuning-length.md");
const TUNING_LENGTH_HIGH: Template = template!("tuning-length-high.md");
const TUNING_LENGTH_HIGH_UNFINISHED: Template = template!("tuning-length-high-unfinished.md");
const DENOISING: Template = template!("denoising.md");

/// `template` filled with `values`, added to `md`.
fn put(
    md: &mut String,
    template: Template,
    values: &[(&str, &dyn Display)],
) -> Result<(), HarnessError> {
    md.push_str(&fill(template, values)?);
    Ok(())
}

/// [`put`], then the blank line that ends a paragraph.
fn paragraph(
    md: &mut String,
    template: Template,
    values: &[(&str, &dyn Display)],
) -> Result<(), HarnessError> {
    put(md, template, values)?;
    md.push('\n');
    Ok(())
}

/// Every cell result under `dir` (`<experiment>/<suite>/<cell>.json`).
pub fn load_results(dir: &Path) -> Result<Vec<CellResult>, HarnessError> {
    let read_dir = |d: &Path| {
        std::fs::read_dir(d).map_err(|source| HarnessError::Read {
            path: d.to_path_buf(),
            source,
        })
    };
    let mut results = Vec::new();
    for experiment in Experiment::ALL {
        let folder = dir.join(experiment.name());
        if !folder.is_dir() {
            continue;
        }
        for suite in read_dir(&folder)? {
            let suite = suite
                .map_err(|source| HarnessError::Read {
                    path: folder.clone(),
                    source,
                })?
                .path();
            if !suite.is_dir() {
                continue;
            }
            let mut files: Vec<PathBuf> = read_dir(&suite)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|e| e == "json"))
                .collect();
            files.sort();
            for path in files {
                let text = std::fs::read_to_string(&path).map_err(|source| HarnessError::Read {
                    path: path.clone(),
                    source,
                })?;
                let result: CellResult =
                    serde_json::from_str(&text).map_err(|source| HarnessError::NotACellResult {
                        path: path.clone(),
                        source,
                    })?;
                results.push(result);
            }
        }
    }
    Ok(results)
}

/// Mean ± population std over seeds of the per-seed task means.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    pub mean: f64,
    pub std: f64,
    pub normalised: Option<f64>,
    pub normalised_std: Option<f64>,
    pub seeds: usize,
    /// Seeds with fewer tasks than the others, left out of the numbers.
    pub partial_seeds: usize,
    pub cells: usize,
}

/// The summary of `cells` (one method and setting of one suite), if any.
pub fn summarise(cells: &[&CellResult]) -> Option<Summary> {
    if cells.is_empty() {
        return None;
    }
    let mut by_seed: BTreeMap<u64, Vec<&CellResult>> = BTreeMap::new();
    for c in cells {
        by_seed.entry(c.cell.seed).or_default().push(c);
    }
    // A seed a stopped run left part-done would be averaged over fewer
    // tasks than the others: only the seeds with the most tasks count.
    let most = by_seed.values().map(Vec::len).max().unwrap_or(0);
    let seeds_run = by_seed.len();
    by_seed.retain(|_, cs| cs.len() == most);
    let cells: Vec<&CellResult> = by_seed.values().flatten().copied().collect();
    let returns: Vec<f64> = by_seed
        .values()
        .map(|cs| mean_std(&cs.iter().map(|c| c.mean_return).collect::<Vec<_>>()).0)
        .collect();
    let normalised: Option<Vec<f64>> = by_seed
        .values()
        .map(|cs| {
            cs.iter()
                .map(|c| c.normalised)
                .collect::<Option<Vec<f64>>>()
                .map(|n| mean_std(&n).0)
        })
        .collect();
    let (mean, std) = mean_std(&returns);
    let n = normalised.as_deref().map(mean_std);
    Some(Summary {
        mean,
        std,
        normalised: n.map(|n| n.0),
        normalised_std: n.map(|n| n.1),
        seeds: by_seed.len(),
        partial_seeds: seeds_run - by_seed.len(),
        cells: cells.len(),
    })
}

/// The paper's numbers (mean ± std), for the cells our tables share with it.
mod paper {
    use super::*;

    /// Table 1, by suite and method (the paper's column order).
    pub fn table1(suite: Suite, method: Method) -> Option<(f64, f64)> {
        let row: [(f64, f64); 9] = match suite {
            Suite::CheetahDir => [
                (935.3, 2.6),
                (934.6, 4.4),
                (-46.2, 3.4),
                (940.2, 1.0),
                (875.2, 4.2),
                (936.9, 4.8),
                (941.5, 3.2),
                (945.3, 7.2),
                (950.6, 1.2),
            ],
            Suite::CheetahVel => [
                (-127.7, 9.9),
                (-43.5, 3.4),
                (-146.6, 2.1),
                (-41.8, 2.1),
                (-63.8, 6.3),
                (-40.1, 3.8),
                (-39.5, 3.7),
                (-35.3, 2.4),
                (-23.0, 1.1),
            ],
            Suite::AntDir => [
                (278.7, 38.7),
                (420.2, 5.1),
                (110.5, 2.2),
                (379.1, 33.7),
                (361.4, 5.6),
                (425.2, 8.6),
                (427.9, 4.3),
                (432.1, 6.7),
                (494.2, 2.3),
            ],
            Suite::Reach => [
                (457.2, 30.3),
                (469.8, 29.9),
                (264.1, 9.6),
                (448.7, 41.3),
                (477.9, 2.1),
                (478.1, 27.8),
                (472.5, 29.0),
                (555.7, 6.8),
                (564.7, 0.7),
            ],
            Suite::AntDirOod => return None,
        };
        Method::ALL
            .iter()
            .position(|&m| m == method)
            .map(|i| row[i])
    }

    /// Table 1's "Sizes" row.
    pub fn size(method: Method) -> &'static str {
        match method {
            Method::SoftPrompt | Method::PromptTuningDt => "0.24K (0.0018%)",
            Method::Adaptor => "13.49K (0.098%)",
            Method::PromptDtFt | Method::PromptDtFtFull => "13.71M (100%)",
            Method::PromptDiffuser => "0.17M (1.24%)",
            _ => "-",
        }
    }

    /// Table 2 (cheetah-vel): by method, prompt initialisation and dataset quality.
    pub fn table2(method: Method, init: Quality, data: Quality) -> Option<(f64, f64)> {
        let q = |q: Quality| Quality::ALL.iter().position(|&x| x == q).unwrap_or(0);
        let ptdt = [
            [(-42.1, 1.3), (-49.9, 1.6), (-89.2, 5.8)],
            [(-41.4, 0.8), (-50.3, 1.9), (-90.3, 5.3)],
            [(-41.2, 0.8), (-50.4, 1.9), (-90.4, 4.8)],
        ];
        let pd = [
            [(-32.6, 1.3), (-34.2, 2.8), (-33.5, 2.0)],
            [(-34.2, 2.8), (-33.5, 2.0), (-34.4, 2.4)],
            [(-33.5, 2.0), (-33.2, 2.2), (-32.5, 1.6)],
        ];
        match method {
            Method::PromptTuningDt => Some(ptdt[q(data)][q(init)]),
            Method::PromptDiffuser => Some(pd[q(data)][q(init)]),
            _ => None,
        }
    }

    /// Table 3 (ant-dir-ood): few-shot and zero-shot.
    pub fn ood(method: Method, zero_shot: bool) -> Option<(f64, f64)> {
        match (method, zero_shot) {
            (Method::PromptDtExpert, false) => Some((526.0, 1.5)),
            (Method::PromptTuningDt, false) => Some((540.8, 8.7)),
            (Method::PromptDiffuser, false) => Some((546.8, 9.3)),
            (Method::PromptDiffuser, true) => Some((329.2, 21.8)),
            _ => None,
        }
    }
}

fn ours(s: Option<Summary>) -> String {
    let Some(s) = s else { return "not run".into() };
    let text = if s.seeds < 2 {
        // One seed has no spread over seeds to give.
        let n = s
            .normalised
            .map_or(String::new(), |n| format!(" (norm. {n:.1})"));
        format!("{:.1}{n}, 1 seed", s.mean)
    } else {
        let n = s.normalised.map_or(String::new(), |n| {
            format!(" (norm. {n:.1} ± {:.1})", s.normalised_std.unwrap_or(0.0))
        });
        format!("{:.1} ± {:.1}{n}", s.mean, s.std)
    };
    match s.partial_seeds {
        0 => text,
        1 => format!("{text} (1 part-done seed left out)"),
        n => format!("{text} ({n} part-done seeds left out)"),
    }
}

fn theirs(p: Option<(f64, f64)>) -> String {
    p.map_or("-".into(), |(m, s)| format!("{m:.1} ± {s:.1}"))
}

/// How far `a` is ahead of `b` on the normalised score (else the return),
/// and what that is beside their spread over seeds.
fn compare(a: Summary, b: Summary) -> (f64, &'static str) {
    let (x, y, sx, sy) = match (a.normalised, b.normalised) {
        (Some(x), Some(y)) => (
            x,
            y,
            a.normalised_std.unwrap_or(0.0),
            b.normalised_std.unwrap_or(0.0),
        ),
        _ => (a.mean, b.mean, a.std, b.std),
    };
    let spread = if a.seeds.min(b.seeds) < 2 {
        "one seed: no spread to compare with"
    } else if (x - y).abs() > sx.max(sy) {
        "beyond the spread over seeds"
    } else {
        "within the spread over seeds"
    };
    (x - y, spread)
}

fn held(yes: bool) -> &'static str {
    if yes { "**held**" } else { "**did not hold**" }
}

/// What the report is made from.
pub struct ReportConfig {
    pub results: PathBuf,
    /// The TTF the plots' text is drawn with.
    pub font: PathBuf,
    /// A tuned diffuser (a folder of `task<III>` checkpoints or one) whose
    /// reverse chain the denoising plot shows, with the data of its conditions.
    pub diffuser: Option<(Suite, usize, PathBuf, PathBuf)>,
    /// `<suite>/prompt-dt` of the cpu- and paper-scale cells, which the
    /// report probes for whether they read their prompts.
    pub checkpoints: PathBuf,
    /// The few-shot data the probe draws its segments from.
    pub data: PathBuf,
}

/// Writes `<results>/REPORT.md` and `<results>/plots/*.png`; returns the report's path.
pub fn write_report(config: &ReportConfig) -> Result<PathBuf, HarnessError> {
    let loaded = load_results(&config.results)?;
    if loaded.is_empty() {
        return Err(HarnessError::NoResults {
            dir: config.results.clone(),
        });
    }
    let (results, stale) = split_stale(loaded, &config.checkpoints)?;
    let font = std::fs::read(&config.font).map_err(|source| HarnessError::FontUnreadable {
        path: config.font.clone(),
        source,
    })?;
    plotters::style::register_font(
        "sans-serif",
        FontStyle::Normal,
        Box::leak(font.into_boxed_slice()),
    )
    .map_err(|_| HarnessError::NotAFont {
        path: config.font.clone(),
    })?;
    let plots = config.results.join("plots");
    std::fs::create_dir_all(&plots).map_err(|source| HarnessError::Write {
        path: plots.clone(),
        source,
    })?;
    let mut md = String::new();
    paragraph(&mut md, REPORT, &[])?;
    stale_note(&mut md, &stale, &config.checkpoints)?;
    let of = |e: Experiment| -> Vec<&CellResult> {
        results.iter().filter(|r| r.cell.experiment == e).collect()
    };
    table1(&mut md, &of(Experiment::Table1), &of(Experiment::Guidance))?;
    probe(&mut md, &results, config)?;
    table2(&mut md, &of(Experiment::Table2))?;
    guidance(&mut md, &of(Experiment::Guidance), &plots)?;
    ood(&mut md, &of(Experiment::Ood))?;
    lambda(&mut md, &of(Experiment::Lambda), &plots)?;
    generator(&mut md, &of(Experiment::Generator))?;
    prompt_length(&mut md, &of(Experiment::PromptLength))?;
    tuning_length(&mut md, &of(Experiment::TuningLength))?;
    if let Some((suite, task, diffuser, data)) = &config.diffuser {
        denoising(&mut md, *suite, *task, diffuser, data, &plots)?;
    }
    let path = config.results.join("REPORT.md");
    pd_numerics::atomic::write_atomically(&path, md.as_bytes()).map_err(|source| {
        HarnessError::Write {
            path: path.clone(),
            source,
        }
    })?;
    Ok(path)
}

/// `results` split into those made from the checkpoints `checkpoints`
/// holds now and the stale rest (made from others, or before cells
/// recorded theirs), which no table may mix in.
fn split_stale(
    results: Vec<CellResult>,
    checkpoints: &Path,
) -> Result<(Vec<CellResult>, Vec<CellResult>), HarnessError> {
    let mut digests = BTreeMap::new();
    let (mut current, mut stale) = (Vec::new(), Vec::new());
    for r in results {
        let digest = match digests.entry((r.cell.suite.name(), r.budget.scale.name())) {
            std::collections::btree_map::Entry::Occupied(known) => known.into_mut(),
            std::collections::btree_map::Entry::Vacant(new) => new.insert(checkpoint_digest(
                checkpoints,
                r.cell.suite,
                r.budget.scale,
            )?),
        };
        if r.checkpoints == *digest {
            current.push(r)
        } else {
            stale.push(r)
        }
    }
    Ok((current, stale))
}

/// Says which cells were left out as stale, and what runs them again.
fn stale_note(
    md: &mut String,
    stale: &[CellResult],
    checkpoints: &Path,
) -> Result<(), HarnessError> {
    let mut groups: BTreeMap<(&str, &str, &str), usize> = BTreeMap::new();
    for r in stale {
        *groups
            .entry((
                r.cell.experiment.name(),
                r.cell.suite.name(),
                r.budget.scale.name(),
            ))
            .or_default() += 1;
    }
    if groups.is_empty() {
        return Ok(());
    }
    let mut cells = String::new();
    for ((experiment, suite, scale), n) in groups {
        put(
            &mut cells,
            STALE_CELLS,
            &[
                ("experiment", &experiment),
                ("suite", &suite),
                ("cells", &n),
                ("scale", &scale),
            ],
        )?;
    }
    put(
        md,
        STALE,
        &[("checkpoints", &checkpoints.display()), ("cells", &cells)],
    )
}

/// The paragraphs under an experiment's heading: its budget, the number
/// of its cells and the time they took.
fn budget(cells: &[&CellResult]) -> Result<String, HarnessError> {
    let Some(c) = cells.first() else {
        return Ok(String::new());
    };
    let b = c.budget;
    Ok(fill(
        BUDGET,
        &[
            ("scale", &b.scale.name()),
            ("episodes", &b.episodes),
            ("tune_steps", &b.tune_steps),
            ("batch_size", &b.batch_size),
            ("full_steps", &b.full_steps),
            ("rank_iterations", &b.rank_iterations),
            ("cells", &cells.len()),
            ("minutes", &cell_minutes(cells)),
        ],
    )?)
}

/// Each suite's summed `tune_seconds + eval_seconds`, in minutes.
fn cell_minutes(cells: &[&CellResult]) -> String {
    let mut minutes: Vec<(Suite, f64)> = Vec::new();
    for c in cells {
        let spent = (c.tune_seconds + c.eval_seconds) / 60.0;
        match minutes.iter_mut().find(|(s, _)| *s == c.cell.suite) {
            Some((_, m)) => *m += spent,
            None => minutes.push((c.cell.suite, spent)),
        }
    }
    minutes
        .iter()
        .map(|(s, m)| format!("{s} {m:.0} min"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The cells of (suite, task, seed) triples that every method found in
/// that suite has finished: a half-run triple would average some methods
/// over more tasks than others.
fn complete_triples<'a>(cells: &[&'a CellResult]) -> Vec<&'a CellResult> {
    use std::collections::BTreeSet;
    let methods = |suite: Suite| {
        cells
            .iter()
            .filter(|c| c.cell.suite == suite)
            .map(|c| c.cell.method)
            .collect::<BTreeSet<_>>()
    };
    cells
        .iter()
        .copied()
        .filter(|c| {
            let done: BTreeSet<Method> = cells
                .iter()
                .filter(|o| {
                    o.cell.suite == c.cell.suite
                        && o.cell.task == c.cell.task
                        && o.cell.seed == c.cell.seed
                })
                .map(|o| o.cell.method)
                .collect();
            done == methods(c.cell.suite)
        })
        .collect()
}

/// Table 1 from `all`; `updates` (the guidance ablation's cells) says what
/// the guided update did where Prompt Diffuser falls short.
fn table1(
    md: &mut String,
    all: &[&CellResult],
    updates: &[&CellResult],
) -> Result<(), HarnessError> {
    if all.is_empty() {
        return Ok(());
    }
    put(md, TABLE1, &[("budget", &budget(all)?)])?;
    let cells = &complete_triples(all);
    if cells.len() < all.len() {
        paragraph(
            md,
            TABLE1_LEFT_OUT,
            &[("cells", &(all.len() - cells.len()))],
        )?;
    }
    let suites: Vec<Suite> = Experiment::Table1
        .suites()
        .into_iter()
        .filter(|s| cells.iter().any(|c| c.cell.suite == *s))
        .collect();
    let get = |suite: Suite, method: Method| {
        summarise(
            &cells
                .iter()
                .copied()
                .filter(|c| c.cell.suite == suite && c.cell.method == method)
                .collect::<Vec<_>>(),
        )
    };
    let _ = writeln!(md, "| | {} |", Method::ALL.map(Method::label).join(" | "));
    let _ = writeln!(md, "|---|{}", "---|".repeat(Method::ALL.len()));
    let sized = suites.first().copied();
    let size = |m: Method| {
        cells
            .iter()
            .find(|c| c.cell.method == m && Some(c.cell.suite) == sized)
            .and_then(|c| c.tuning)
            .map_or("-".to_string(), |t| {
                let share = 100.0 * t.tuned_parameters as f64 / t.plm_parameters.max(1) as f64;
                format!("{} ({share:.3}%)", t.tuned_parameters)
            })
    };
    let _ = writeln!(
        md,
        "| Sizes (here, {}) | {} |",
        sized.map_or(String::new(), |s| s.to_string()),
        Method::ALL.map(size).join(" | ")
    );
    let _ = writeln!(
        md,
        "| Sizes (paper) | {} |",
        Method::ALL.map(paper::size).join(" | ")
    );
    for &suite in &suites {
        let count = cells.iter().filter(|c| c.cell.suite == suite).count();
        let expected = suite.test_tasks().len()
            * Method::ALL.len()
            * cells
                .iter()
                .filter(|c| c.cell.suite == suite)
                .map(|c| c.cell.seed)
                .collect::<std::collections::BTreeSet<_>>()
                .len();
        let _ = writeln!(
            md,
            "| {suite} (here, {count} of {expected} cells) | {} |",
            Method::ALL.map(|m| ours(get(suite, m))).join(" | ")
        );
        let _ = writeln!(
            md,
            "| {suite} (paper) | {} |",
            Method::ALL
                .map(|m| theirs(paper::table1(suite, m)))
                .join(" | ")
        );
    }
    let average = |m: Method| -> Option<f64> {
        let scores: Option<Vec<f64>> = suites
            .iter()
            .map(|&s| get(s, m).and_then(|x| x.normalised))
            .collect();
        scores.filter(|s| !s.is_empty()).map(|s| mean_std(&s).0)
    };
    let _ = writeln!(
        md,
        "| Average normalised (here, {} suites) | {} |",
        suites.len(),
        Method::ALL
            .map(|m| average(m).map_or("-".into(), |a| format!("{a:.1}")))
            .join(" | ")
    );
    let paper_avg = [385.9, 445.3, 45.5, 431.6, 412.7, 450.0, 450.3, 474.4, 496.6];
    let _ = writeln!(
        md,
        "| Average return (paper, 4 suites) | {} |\n",
        paper_avg.map(|a| format!("{a:.1}")).join(" | ")
    );
    let missing: Vec<String> = Experiment::Table1
        .suites()
        .into_iter()
        .filter(|s| !suites.contains(s))
        .map(|s| s.to_string())
        .collect();
    if !missing.is_empty() {
        paragraph(md, TABLE1_MISSING, &[("suites", &missing.join(", "))])?;
    }
    paragraph(md, TABLE1_CLAIMS, &[])?;
    let pd = average(Method::PromptDiffuser);
    let peft: Vec<(Method, f64)> = [Method::SoftPrompt, Method::Adaptor, Method::PromptTuningDt]
        .into_iter()
        .filter_map(|m| average(m).map(|a| (m, a)))
        .collect();
    if let (Some(pd), false) = (pd, peft.is_empty()) {
        let best = peft
            .iter()
            .copied()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .expect("not empty");
        let (pd_score, best_score) = (format!("{pd:.1}"), format!("{:.1}", best.1));
        put(
            md,
            TABLE1_PEFT,
            &[
                ("held", &held(pd > best.1)),
                ("prompt_diffuser", &pd_score),
                ("best", &best.0.label()),
                ("best_score", &best_score),
            ],
        )?;
        if let (true, Some(expert)) = (pd <= best.1, average(Method::PromptDtExpert)) {
            let versus = if pd > expert {
                "better than"
            } else {
                "no better than"
            };
            put(
                md,
                TABLE1_MEASURED,
                &[
                    ("prompt_diffuser", &pd_score),
                    ("expert", &format!("{expert:.1}")),
                    ("versus", &versus),
                    ("best", &best.0.label()),
                    ("best_score", &best_score),
                ],
            )?;
            let mut table = String::new();
            let same_settings: Vec<&CellResult> = updates
                .iter()
                .copied()
                .filter(|c| c.cell.guidance == Guidance::Projected && c.cell.lambda == 1.0)
                .collect();
            let rows = update_table(&mut table, &same_settings)?;
            if !rows.is_empty() {
                paragraph(md, TABLE1_STEERED, &[("shares", &update_shares(&rows))])?;
                md.push_str(&table);
            }
        }
    }
    if let (Some(pd), Some(full)) = (pd, average(Method::PromptDtFtFull)) {
        put(
            md,
            TABLE1_FT_FULL,
            &[
                ("held", &held(full >= pd)),
                ("full", &format!("{full:.1}")),
                ("prompt_diffuser", &format!("{pd:.1}")),
            ],
        )?;
    }
    if let (Some(e), Some(r)) = (
        average(Method::PromptDtExpert),
        average(Method::PromptDtRandom),
    ) {
        put(
            md,
            TABLE1_EXPERT_PROMPTS,
            &[
                ("held", &held(e > r)),
                ("expert", &format!("{e:.1}")),
                ("random", &format!("{r:.1}")),
            ],
        )?;
    }
    for &suite in &suites {
        if let (Some(pd), Some(expert)) = (
            get(suite, Method::PromptDiffuser),
            get(suite, Method::PromptDtExpert),
        ) {
            let (gap, spread) = compare(pd, expert);
            put(
                md,
                TABLE1_SUITE,
                &[
                    ("suite", &suite),
                    ("held", &held(gap > 0.0)),
                    ("gap", &format!("{gap:+.1}")),
                    ("spread", &spread),
                ],
            )?;
        }
    }
    md.push('\n');
    Ok(())
}

/// For each suite of the cpu- and paper-scale results: does its Prompt-DT
/// read the prompt? Every prompt-tuning method can only act through it.
fn probe(
    md: &mut String,
    results: &[CellResult],
    config: &ReportConfig,
) -> Result<(), HarnessError> {
    let mut suites: Vec<Suite> = results
        .iter()
        .filter(|r| r.budget.scale != pd_model::Scale::Smoke)
        .map(|r| r.cell.suite)
        .collect();
    suites.sort_by_key(|&s| Suite::ALL.iter().position(|&known| known == s));
    suites.dedup();
    let mut rows = String::new();
    for suite in suites {
        let model_err = |source| HarnessError::Probe {
            suite,
            source: Box::new(source),
        };
        let dir = config.checkpoints.join(suite.name()).join("prompt-dt");
        if !dir.join("config.json").is_file() {
            continue;
        }
        let (checkpoint, model) = pd_model::load_frozen(&dir, suite).map_err(model_err)?;
        let datasets = pd_model::load_expert_data(&config.data, suite, &suite.test_tasks())
            .map_err(model_err)?;
        let refs: Vec<&pd_data::Dataset> = datasets.iter().collect();
        let p = pd_model::probe_prompts(&model, &checkpoint, &refs, 256, 0).map_err(model_err)?;
        let n = p.tasks.len();
        let (own, others) = (p.own_prompt_loss(), p.other_prompts_loss());
        let spread = (0..n)
            .map(|i| {
                let row = &p.loss[i];
                (row.iter().copied().fold(f64::MIN, f64::max)
                    - row.iter().copied().fold(f64::MAX, f64::min))
                    / row[i]
            })
            .fold(0.0, f64::max);
        let rtg = (0..n)
            .map(|i| (p.rtg_zeroed[i] - p.loss[i][i]).abs() / p.loss[i][i])
            .fold(0.0, f64::max);
        let _ = writeln!(
            rows,
            "| {suite} | `{}` | {own:.4} | {others:.4} | {:.1}% | {:.1}% |",
            dir.display(),
            100.0 * spread,
            100.0 * rtg
        );
    }
    if rows.is_empty() {
        return Ok(());
    }
    put(md, PROBE, &[("rows", &rows)])
}

fn table2(md: &mut String, cells: &[&CellResult]) -> Result<(), HarnessError> {
    if cells.is_empty() {
        return Ok(());
    }
    let methods = [Method::PromptTuningDt, Method::PromptDiffuser];
    let mut table = String::new();
    let _ = writeln!(
        table,
        "| dataset | {} |",
        methods
            .iter()
            .flat_map(|m| Quality::ALL.map(|q| format!("{} ({q} init)", m.label())))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    let _ = writeln!(table, "|---|{}", "---|".repeat(6));
    let get = |m: Method, init: Quality, data: Quality| {
        summarise(
            &cells
                .iter()
                .copied()
                .filter(|c| c.cell.method == m && c.cell.init == init && c.cell.data == data)
                .collect::<Vec<_>>(),
        )
    };
    for data in Quality::ALL {
        let row: Vec<String> = methods
            .iter()
            .flat_map(|&m| {
                Quality::ALL.map(|init| {
                    format!(
                        "{} / paper {}",
                        ours(get(m, init, data)),
                        theirs(paper::table2(m, init, data))
                    )
                })
            })
            .collect();
        let _ = writeln!(table, "| {data} | {} |", row.join(" | "));
    }
    put(
        md,
        TABLE2,
        &[("budget", &budget(cells)?), ("table", &table)],
    )?;
    let diffuser_cells = || {
        cells
            .iter()
            .filter(|c| c.cell.method == Method::PromptDiffuser && c.cell.init != c.cell.data)
    };
    let before = diffuser_cells().filter(|c| !c.init_gives_prompts).count();
    if before > 0 {
        paragraph(
            md,
            TABLE2_BEFORE_INIT,
            &[("before", &before), ("of", &diffuser_cells().count())],
        )?;
    }
    let spread = |m: Method| -> Option<f64> {
        let v: Vec<f64> = Quality::ALL
            .iter()
            .flat_map(|&i| Quality::ALL.map(move |d| (i, d)))
            .filter_map(|(i, d)| get(m, i, d).map(|s| s.mean))
            .collect();
        (v.len() == 9).then(|| {
            v.iter().copied().fold(f64::MIN, f64::max) - v.iter().copied().fold(f64::MAX, f64::min)
        })
    };
    if let (Some(p), Some(d)) = (
        spread(Method::PromptTuningDt),
        spread(Method::PromptDiffuser),
    ) {
        paragraph(
            md,
            TABLE2_CLAIM,
            &[
                ("held", &held(d < p)),
                ("prompt_diffuser", &format!("{d:.1}")),
                ("prompt_tuning_dt", &format!("{p:.1}")),
            ],
        )?;
    }
    Ok(())
}

/// One bar per variant and suite: the normalised score minus `dm`'s.
fn guidance(md: &mut String, cells: &[&CellResult], plots: &Path) -> Result<(), HarnessError> {
    if cells.is_empty() {
        return Ok(());
    }
    let suites: Vec<Suite> = Experiment::Guidance
        .suites()
        .into_iter()
        .filter(|s| cells.iter().any(|c| c.cell.suite == *s))
        .collect();
    let get = |s: Suite, g: Guidance| {
        summarise(
            &cells
                .iter()
                .copied()
                .filter(|c| c.cell.suite == s && c.cell.guidance == g)
                .collect::<Vec<_>>(),
        )
    };
    let mut table = String::new();
    let _ = writeln!(
        table,
        "| suite | {} | projected − dm |",
        Guidance::ALL.map(|g| format!("`{g}`")).join(" | ")
    );
    let _ = writeln!(table, "|---|{}---|", "---|".repeat(4));
    let mut bars = Vec::new();
    for &suite in &suites {
        let dm = get(suite, Guidance::Dm);
        let row = Guidance::ALL.map(|g| ours(get(suite, g)));
        let delta = |g: Guidance| -> Option<f64> {
            let (a, b) = (get(suite, g)?, dm?);
            Some(
                a.normalised
                    .zip(b.normalised)
                    .map_or(a.mean - b.mean, |(x, y)| x - y),
            )
        };
        let _ = writeln!(
            table,
            "| {suite} | {} | {} |",
            row.join(" | "),
            delta(Guidance::Projected).map_or("-".into(), |d| format!("{d:+.2}"))
        );
        bars.push((suite, Guidance::ALL.map(delta)));
    }
    let projected_best: Vec<bool> = suites
        .iter()
        .filter_map(|&s| {
            let scores: Option<Vec<f64>> = Guidance::ALL
                .iter()
                .map(|&g| get(s, g).map(|x| x.normalised.unwrap_or(x.mean)))
                .collect();
            scores.map(|v| v[3] >= v.iter().copied().fold(f64::MIN, f64::max))
        })
        .collect();
    paragraph(
        md,
        GUIDANCE,
        &[
            ("budget", &budget(cells)?),
            ("table", &table),
            (
                "held",
                &held(!projected_best.is_empty() && projected_best.iter().all(|&b| b)),
            ),
            ("best", &projected_best.iter().filter(|&&b| b).count()),
            ("suites", &projected_best.len()),
        ],
    )?;
    let rows = update_table(md, cells)?;
    if !rows.is_empty() {
        paragraph(md, GUIDANCE_SHARES, &[("shares", &update_shares(&rows))])?;
    }
    let path = plots.join("guidance.png");
    draw_bars(
        &path,
        "Guidance variants: normalised score minus dm's",
        &bars,
    )
    .map_err(|source| HarnessError::Plot {
        path: path.clone(),
        source,
    })?;
    paragraph(md, GUIDANCE_PLOT, &[])
}

/// What the guided update did in `cells`' diffuser tunings (those that
/// recorded it), per suite, variant, λ and tuning steps: the two gradients' median norms
/// and their ratio, the largest g_DT, how often g_DT outweighed g_DM, their
/// cosine, how often the projection fired, and the angle between the
/// merged update and g_DM (medians and means over the cells). Returns, for
/// each suite's `projected` row, the median ratio ‖g_DT‖/‖g_DM‖ and the
/// share of steps where g_DT outweighed g_DM.
fn update_table(
    md: &mut String,
    cells: &[&CellResult],
) -> Result<Vec<(Suite, f64, f64)>, HarnessError> {
    let mut groups: BTreeMap<(usize, usize, u64, usize), Vec<crate::experiment::GuidanceSummary>> =
        BTreeMap::new();
    let suites = Experiment::Table1.suites();
    for c in cells {
        if let (Some(g), Some(s)) = (c.guidance, suites.iter().position(|&s| s == c.cell.suite)) {
            let variant = Guidance::ALL
                .iter()
                .position(|&v| v == c.cell.guidance)
                .expect("a variant");
            let steps = c.cell.tuning_steps(&c.budget);
            groups
                .entry((s, variant, c.cell.lambda.to_bits(), steps))
                .or_default()
                .push(g);
        }
    }
    let mut projected = Vec::new();
    if groups.is_empty() {
        return Ok(projected);
    }
    let mut rows = String::new();
    for ((s, v, lambda, steps), gs) in &groups {
        let mean = |f: &dyn Fn(&crate::experiment::GuidanceSummary) -> f64| {
            gs.iter().map(f).sum::<f64>() / gs.len() as f64
        };
        let both = gs
            .iter()
            .all(|g| g.dm_norm_median > 0.0 && g.dt_norm_median > 0.0);
        let ratio = both.then(|| {
            median(
                gs.iter()
                    .map(|g| g.dt_norm_median / g.dm_norm_median)
                    .collect(),
            )
        });
        let angle = gs.iter().all(|g| g.dm_norm_median > 0.0).then(|| {
            mean(&|g| g.merged_dm_cosine)
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        });
        let prompt_norms: Option<Vec<f64>> = gs
            .iter()
            .map(|g| g.prompt_norm_median.filter(|&n| n > 0.0))
            .collect();
        let gain = prompt_norms.as_ref().map(|n| {
            median(
                gs.iter()
                    .zip(n)
                    .map(|(g, n)| g.dt_norm_median / n)
                    .collect(),
            )
        });
        let prompt_norm = prompt_norms.map(median);
        let text = |x: Option<String>| x.unwrap_or_else(|| "-".into());
        let _ = writeln!(
            rows,
            "| {} | `{}` | {} | {} | {} | {:.3} | {:.3} | {} | {:.3e} | {:.0} % | {:+.3} | {:.0} % | {} | {} | {} |",
            suites[*s],
            Guidance::ALL[*v],
            f64::from_bits(*lambda),
            steps,
            gs.len(),
            median(gs.iter().map(|g| g.dm_norm_median).collect()),
            median(gs.iter().map(|g| g.dt_norm_median).collect()),
            text(ratio.map(|r| format!("{:.1} %", 100.0 * r))),
            gs.iter().map(|g| g.dt_norm_max).fold(0.0, f64::max),
            100.0 * mean(&|g| g.dt_larger_share),
            mean(&|g| g.cosine),
            100.0 * mean(&|g| g.projected_share),
            text(angle.map(|a| format!("{a:.1}°"))),
            text(prompt_norm.map(|n| format!("{n:.2e}"))),
            text(gain.map(|g| format!("{g:.3e}")))
        );
        if let (Guidance::Projected, Some(ratio)) = (Guidance::ALL[*v], ratio) {
            projected.push((suites[*s], ratio, mean(&|g| g.dt_larger_share)));
        }
    }
    put(md, UPDATES, &[("rows", &rows)])?;
    Ok(projected)
}

/// "cheetah-vel 34 % (7 % of steps)"-style list of [`update_table`]'s rows.
fn update_shares(rows: &[(Suite, f64, f64)]) -> String {
    rows.iter()
        .map(|(suite, ratio, larger)| {
            format!(
                "{suite} {:.0} % ({:.0} % of its steps)",
                100.0 * ratio,
                100.0 * larger
            )
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn ood(md: &mut String, cells: &[&CellResult]) -> Result<(), HarnessError> {
    if cells.is_empty() {
        return Ok(());
    }
    let get = |method: Method, zero_shot: bool| {
        summarise(
            &cells
                .iter()
                .copied()
                .filter(|c| c.cell.method == method && c.cell.zero_shot == zero_shot)
                .collect::<Vec<_>>(),
        )
    };
    let mut rows = String::new();
    for (method, zero_shot) in [
        (Method::PromptDtExpert, false),
        (Method::PromptTuningDt, false),
        (Method::PromptDiffuser, false),
        (Method::PromptDiffuser, true),
    ] {
        let _ = writeln!(
            rows,
            "| {} | {} | {} | {} |",
            method.label(),
            if zero_shot { "zero-shot" } else { "few-shot" },
            ours(get(method, zero_shot)),
            theirs(paper::ood(method, zero_shot))
        );
    }
    put(md, OOD, &[("budget", &budget(cells)?), ("rows", &rows)])?;
    if let (Some(pd), Some(expert), Some(tuning)) = (
        get(Method::PromptDiffuser, false),
        get(Method::PromptDtExpert, false),
        get(Method::PromptTuningDt, false),
    ) {
        let ((over_expert, expert_spread), (over_tuning, tuning_spread)) =
            (compare(pd, expert), compare(pd, tuning));
        put(
            md,
            OOD_FEW_SHOT,
            &[
                ("held", &held(over_expert > 0.0 && over_tuning > 0.0)),
                ("over_expert", &format!("{over_expert:+.1}")),
                ("expert_spread", &expert_spread),
                ("over_tuning", &format!("{over_tuning:+.1}")),
                ("tuning_spread", &tuning_spread),
            ],
        )?;
    }
    if let Some(score) = get(Method::PromptDiffuser, true).and_then(|s| s.normalised) {
        put(
            md,
            OOD_ZERO_SHOT,
            &[
                ("held", &held(score > 0.0)),
                ("score", &format!("{score:.1}")),
            ],
        )?;
    }
    md.push('\n');
    Ok(())
}

fn lambda(md: &mut String, cells: &[&CellResult], plots: &Path) -> Result<(), HarnessError> {
    if cells.is_empty() {
        return Ok(());
    }
    put(md, LAMBDA, &[("budget", &budget(cells)?)])?;
    let mut points = Vec::new();
    for lambda in Experiment::LAMBDAS {
        let s = summarise(
            &cells
                .iter()
                .copied()
                .filter(|c| c.cell.lambda == lambda)
                .collect::<Vec<_>>(),
        );
        let _ = writeln!(md, "| {lambda} | {} |", ours(s));
        if let Some(s) = s {
            points.push((
                lambda,
                s.normalised.unwrap_or(s.mean),
                s.normalised_std.unwrap_or(s.std),
            ));
        }
    }
    if let Some(best) = points.iter().max_by(|a, b| a.1.total_cmp(&b.1)) {
        md.push('\n');
        paragraph(md, LAMBDA_BEST, &[("lambda", &best.0)])?;
    }
    let path = plots.join("lambda.png");
    draw_line(
        &path,
        "λ sweep: normalised score (± std over seeds)",
        "λ",
        &points,
    )
    .map_err(|source| HarnessError::Plot {
        path: path.clone(),
        source,
    })?;
    paragraph(md, LAMBDA_PLOT, &[])
}

fn generator(md: &mut String, cells: &[&CellResult]) -> Result<(), HarnessError> {
    if cells.is_empty() {
        return Ok(());
    }
    let suites: Vec<Suite> = Experiment::Generator
        .suites()
        .into_iter()
        .filter(|s| cells.iter().any(|c| c.cell.suite == *s))
        .collect();
    let of = |s: Suite, g: GeneratorKind| {
        cells
            .iter()
            .copied()
            .filter(|c| c.cell.suite == s && c.cell.generator == g)
            .collect::<Vec<_>>()
    };
    let size = |s: Suite, g: GeneratorKind| {
        of(s, g)
            .iter()
            .find_map(|c| c.tuning.map(|t| t.tuned_parameters.to_string()))
            .unwrap_or_else(|| "-".into())
    };
    let mut rows = String::new();
    let mut wins = Vec::new();
    for &suite in &suites {
        let (d, v) = (
            summarise(&of(suite, GeneratorKind::Diffusion)),
            summarise(&of(suite, GeneratorKind::Vae)),
        );
        let gap = d.zip(v).map(|(d, v)| {
            let (a, b, spread) = match (d.normalised, v.normalised) {
                (Some(a), Some(b)) => (
                    a,
                    b,
                    d.normalised_std
                        .unwrap_or(0.0)
                        .max(v.normalised_std.unwrap_or(0.0)),
                ),
                _ => (d.mean, v.mean, d.std.max(v.std)),
            };
            wins.push(a > b);
            let note = if d.seeds.min(v.seeds) < 2 {
                " (one seed: no spread to compare with)"
            } else if (a - b).abs() > spread {
                ""
            } else {
                " (within the spread over seeds)"
            };
            format!("{:+.2}{note}", a - b)
        });
        let _ = writeln!(
            rows,
            "| {suite} | {} | {} | {} | {} / {} |",
            ours(d),
            ours(v),
            gap.unwrap_or_else(|| "-".into()),
            size(suite, GeneratorKind::Diffusion),
            size(suite, GeneratorKind::Vae)
        );
    }
    paragraph(
        md,
        GENERATOR,
        &[
            ("budget", &budget(cells)?),
            ("rows", &rows),
            ("held", &held(!wins.is_empty() && wins.iter().all(|&w| w))),
            ("wins", &wins.iter().filter(|&&w| w).count()),
            ("suites", &wins.len()),
        ],
    )
}

fn prompt_length(md: &mut String, cells: &[&CellResult]) -> Result<(), HarnessError> {
    if cells.is_empty() {
        return Ok(());
    }
    let lengths = Experiment::PROMPT_LENGTHS;
    let mut table = String::new();
    let _ = writeln!(
        table,
        "| suite | method | {} |\n|---|---|{}",
        lengths.map(|k| format!("K* = {k}")).join(" | "),
        "---|".repeat(lengths.len())
    );
    let suites: Vec<Suite> = Experiment::PromptLength
        .suites()
        .into_iter()
        .filter(|s| cells.iter().any(|c| c.cell.suite == *s))
        .collect();
    let mut verdicts = Vec::new();
    for &suite in &suites {
        let of = |m: Method, k: usize| {
            summarise(
                &cells
                    .iter()
                    .copied()
                    .filter(|c| {
                        c.cell.suite == suite && c.cell.method == m && c.cell.prompt_len == k
                    })
                    .collect::<Vec<_>>(),
            )
        };
        for method in [Method::PromptDtExpert, Method::PromptDiffuser] {
            let _ = writeln!(
                table,
                "| {suite} | {} | {} |",
                method.label(),
                lengths.map(|k| ours(of(method, k))).join(" | ")
            );
        }
        for k in lengths {
            if let (Some(pd), Some(dt)) =
                (of(Method::PromptDiffuser, k), of(Method::PromptDtExpert, k))
            {
                let (gap, spread) = compare(pd, dt);
                verdicts.push((
                    gap >= 0.0,
                    format!("{suite} K* = {k}: {gap:+.2} ({spread})"),
                ));
            }
        }
    }
    let (verdict, ahead, gaps) = tally(&verdicts);
    paragraph(
        md,
        PROMPT_LENGTH,
        &[
            ("budget", &budget(cells)?),
            ("table", &table),
            ("held", &verdict),
            ("ahead", &ahead),
            ("compared", &verdicts.len()),
            ("gaps", &gaps),
        ],
    )
}

/// A claim over several comparisons, each (whether it went the claim's
/// way, its gap in words): held or not, how many went its way, the gaps.
fn tally(verdicts: &[(bool, String)]) -> (&'static str, usize, String) {
    let ahead = verdicts.iter().filter(|(yes, _)| *yes).count();
    let gaps: Vec<&str> = verdicts.iter().map(|(_, text)| text.as_str()).collect();
    (
        held(!verdicts.is_empty() && ahead == verdicts.len()),
        ahead,
        gaps.join("; "),
    )
}

fn tuning_length(md: &mut String, cells: &[&CellResult]) -> Result<(), HarnessError> {
    if cells.is_empty() {
        return Ok(());
    }
    let high = Experiment::TUNING_LAMBDA;
    let of = |m: Method, g: Option<Guidance>, lambda: f64, steps: Option<usize>| {
        cells
            .iter()
            .copied()
            .filter(|c| {
                c.cell.method == m
                    && g.is_none_or(|g| c.cell.guidance == g)
                    && c.cell.lambda == lambda
                    && c.cell.tune_steps == steps
            })
            .collect::<Vec<_>>()
    };
    let expert = summarise(&of(Method::PromptDtExpert, None, 1.0, None));
    let mut rows = String::new();
    let steps: std::collections::BTreeSet<usize> =
        cells.iter().filter_map(|c| c.cell.tune_steps).collect();
    let longest = steps.last().copied();
    let runs = cells
        .iter()
        .filter(|c| c.cell.method == Method::PromptDtExpert)
        .count();
    let (mut over_dm, mut over_expert, mut high_over_dm, mut high_over_expert) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for &n in &steps {
        // A column a stopped run left part-done would be averaged over other tasks than the expert prompts':
        // it is shown by its count alone and compared with nothing.
        let column = |g: Guidance, lambda: f64| {
            let done = of(Method::PromptDiffuser, Some(g), lambda, Some(n));
            if done.len() < runs {
                (None, format!("part-done: {} of {runs} cells", done.len()))
            } else {
                let summary = summarise(&done);
                (summary, ours(summary))
            }
        };
        let ((dm, dm_text), (projected, projected_text)) =
            (column(Guidance::Dm, 1.0), column(Guidance::Projected, 1.0));
        let gap = |a: Option<Summary>, b: Option<Summary>, verdicts: &mut Vec<(bool, String)>| {
            a.zip(b).map_or("-".to_string(), |(a, b)| {
                let (gap, spread) = compare(a, b);
                verdicts.push((gap > 0.0, format!("{n} steps: {gap:+.2} ({spread})")));
                format!("{gap:+.2} ({spread})")
            })
        };
        let (to_dm, to_expert) = (
            gap(projected, dm, &mut over_dm),
            gap(projected, expert, &mut over_expert),
        );
        let (high_text, high_to_dm, high_to_expert) = if Some(n) == longest {
            let (summary, text) = column(Guidance::Projected, high);
            (
                text,
                gap(summary, dm, &mut high_over_dm),
                gap(summary, expert, &mut high_over_expert),
            )
        } else {
            ("not run".to_string(), "-".to_string(), "-".to_string())
        };
        let _ = writeln!(
            rows,
            "| {n} | {dm_text} | {projected_text} | {to_dm} | {to_expert} | {high_text} | {high_to_dm} | {high_to_expert} |"
        );
    }
    let claim = |verdicts: &[(bool, String)]| {
        let (verdict, ahead, gaps) = tally(verdicts);
        format!("{verdict} ({ahead} of {} lengths: {gaps})", verdicts.len())
    };
    put(
        md,
        TUNING_LENGTH,
        &[
            ("budget", &budget(cells)?),
            ("high", &high),
            ("expert", &ours(expert)),
            ("rows", &rows),
            ("over_dm", &claim(&over_dm)),
            ("over_expert", &claim(&over_expert)),
        ],
    )?;
    if high_over_expert.is_empty() {
        paragraph(md, TUNING_LENGTH_HIGH_UNFINISHED, &[("high", &high)])?;
    } else {
        paragraph(
            md,
            TUNING_LENGTH_HIGH,
            &[
                ("high", &high),
                ("over_dm", &claim(&high_over_dm)),
                ("over_expert", &claim(&high_over_expert)),
            ],
        )?;
    }
    // How far λ moves the update off g_DM at each length: the mechanism behind the rows above.
    update_table(
        md,
        &cells
            .iter()
            .copied()
            .filter(|c| {
                c.cell.method == Method::PromptDiffuser && c.cell.guidance == Guidance::Projected
            })
            .collect::<Vec<_>>(),
    )?;
    Ok(())
}

/// The reverse chain of one generated prompt: each token's reward value, and its first state value, against the step.
fn denoising(
    md: &mut String,
    suite: Suite,
    task: usize,
    diffuser: &Path,
    data: &Path,
    plots: &Path,
) -> Result<(), HarnessError> {
    use pd_prompt::{Condition, DiffuserPrompts, PromptBackend};
    use pd_protocol::{GeneratorId, Message, Prompt, PromptRequest};
    let mut backend = DiffuserPrompts::new(diffuser, data, Quality::Expert, Condition::FewShot, 0);
    let index = pd_protocol::suite_wire_id(suite.name())
        .map_err(|source| HarnessError::Denoising { suite, source })?;
    let mut frames: Vec<(u32, Vec<f32>, usize)> = Vec::new();
    let mut prompt = Prompt::zeroed();
    backend.generate(
        &PromptRequest::new(
            0,
            index,
            task as u32,
            0.0,
            pd_data::PROMPT_LEN,
            GeneratorId::Diffuser,
        )?,
        &mut |f| {
            frames.push((f.k, f.values().to_vec(), f.obs_dim() + f.act_dim() + 1));
            Ok(())
        },
        &mut prompt,
    )?;
    let Some(&(total, _, width)) = frames.first() else {
        return Ok(());
    };
    let tokens = frames[0].1.len() / width;
    let series = |column: usize| -> Vec<Vec<(f64, f64)>> {
        (0..tokens)
            .map(|t| {
                frames
                    .iter()
                    .map(|(k, v, _)| (f64::from(total - k), f64::from(v[t * width + column])))
                    .collect()
            })
            .collect()
    };
    let path = plots.join("denoising.png");
    draw_chains(
        &path,
        &format!(
            "Denoising a {suite} task {task} prompt: reward token (top), first state value (bottom)"
        ),
        &series(width - 1),
        &series(0),
    )
    .map_err(|source| HarnessError::Plot {
        path: path.clone(),
        source,
    })?;
    paragraph(
        md,
        DENOISING,
        &[
            ("diffuser", &diffuser.display()),
            ("suite", &suite),
            ("task", &task),
            ("steps", &total),
        ],
    )
}

type DrawResult = Result<(), Box<dyn std::error::Error + Send + Sync>>;

const PALETTE: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];

fn draw_bars(path: &Path, title: &str, bars: &[(Suite, [Option<f64>; 4])]) -> DrawResult {
    let root = BitMapBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let values: Vec<f64> = bars
        .iter()
        .flat_map(|(_, v)| v.iter().flatten().copied())
        .collect();
    let (lo, hi) = (
        values.iter().copied().fold(0.0, f64::min),
        values.iter().copied().fold(0.0, f64::max),
    );
    let pad = ((hi - lo) * 0.15).max(0.5);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..bars.len() as f64, (lo - pad)..(hi + pad))?;
    let names: Vec<String> = bars.iter().map(|(s, _)| s.to_string()).collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(bars.len() * 2 + 1)
        .x_label_formatter(&|x| {
            let i = x.floor() as usize;
            if (x - x.floor() - 0.5).abs() < 0.26 {
                names.get(i).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc("normalised score − dm")
        .draw()?;
    for (g, guidance) in Guidance::ALL.iter().enumerate() {
        let color = PALETTE[g];
        chart
            .draw_series(bars.iter().enumerate().filter_map(|(i, (_, v))| {
                v[g].map(|y| {
                    let x0 = i as f64 + 0.1 + 0.2 * g as f64;
                    Rectangle::new([(x0, 0.0), (x0 + 0.18, y)], color.filled())
                })
            }))?
            .label(guidance.name())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

fn draw_line(path: &Path, title: &str, x_desc: &str, points: &[(f64, f64, f64)]) -> DrawResult {
    let root = BitMapBackend::new(path, (800, 450)).into_drawing_area();
    root.fill(&WHITE)?;
    let (lo, hi) = points
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &(_, y, s)| {
            (lo.min(y - s), hi.max(y + s))
        });
    let pad = ((hi - lo) * 0.15).max(0.5);
    let x_max = points.iter().map(|p| p.0).fold(1.0, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.2..x_max + 0.2, (lo - pad)..(hi + pad))?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc("normalised score")
        .draw()?;
    chart.draw_series(LineSeries::new(
        points.iter().map(|&(x, y, _)| (x, y)),
        PALETTE[0].stroke_width(2),
    ))?;
    chart.draw_series(
        points
            .iter()
            .map(|&(x, y, _)| Circle::new((x, y), 4, PALETTE[0].filled())),
    )?;
    chart.draw_series(
        points
            .iter()
            .map(|&(x, y, s)| PathElement::new(vec![(x, y - s), (x, y + s)], PALETTE[0])),
    )?;
    root.present()?;
    Ok(())
}

fn draw_chains(
    path: &Path,
    title: &str,
    top: &[Vec<(f64, f64)>],
    bottom: &[Vec<(f64, f64)>],
) -> DrawResult {
    let root = BitMapBackend::new(path, (900, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", 20))?;
    let (upper, lower) = root.split_vertically(330);
    for (area, lines, desc) in [(&upper, top, "reward token"), (&lower, bottom, "state[0]")] {
        let all: Vec<(f64, f64)> = lines.iter().flatten().copied().collect();
        let x_max = all.iter().map(|p| p.0).fold(1.0, f64::max);
        let (lo, hi) = all.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &(_, y)| {
            (lo.min(y), hi.max(y))
        });
        let pad = ((hi - lo) * 0.1).max(1e-3);
        let mut chart = ChartBuilder::on(area)
            .margin(15)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..x_max, (lo - pad)..(hi + pad))?;
        chart
            .configure_mesh()
            .x_desc("reverse step (N − k)")
            .y_desc(desc)
            .draw()?;
        for (t, line) in lines.iter().enumerate() {
            chart.draw_series(LineSeries::new(
                line.iter().copied(),
                PALETTE[t % PALETTE.len()].stroke_width(2),
            ))?;
        }
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [Template; 34] = [
        REPORT,
        STALE,
        STALE_CELLS,
        BUDGET,
        TABLE1,
        TABLE1_LEFT_OUT,
        TABLE1_MISSING,
        TABLE1_CLAIMS,
        TABLE1_PEFT,
        TABLE1_MEASURED,
        TABLE1_STEERED,
        TABLE1_FT_FULL,
        TABLE1_EXPERT_PROMPTS,
        TABLE1_SUITE,
        PROBE,
        TABLE2,
        TABLE2_CLAIM,
        TABLE2_BEFORE_INIT,
        GUIDANCE,
        GUIDANCE_SHARES,
        GUIDANCE_PLOT,
        UPDATES,
        OOD,
        OOD_FEW_SHOT,
        OOD_ZERO_SHOT,
        LAMBDA,
        LAMBDA_BEST,
        LAMBDA_PLOT,
        GENERATOR,
        PROMPT_LENGTH,
        TUNING_LENGTH,
        TUNING_LENGTH_HIGH,
        TUNING_LENGTH_HIGH_UNFINISHED,
        DENOISING,
    ];

    /// Every file under templates/ is read by the report, and ends as
    /// [`crate::template`] says: with its last line's newline and no blank
    /// line (an editor that trims or adds one would change REPORT.md).
    #[test]
    fn every_template_is_used_and_ends_with_one_newline() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("templates");
        let mut files: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        files.sort();
        let mut used: Vec<String> = ALL.iter().map(|t| t.name.to_string()).collect();
        used.sort();
        assert_eq!(files, used, "templates/ against the report's templates");
        for t in ALL {
            assert!(
                t.text.ends_with('\n') && !t.text.ends_with("\n\n"),
                "{} must end with exactly one newline",
                t.name
            );
        }
    }
}
