//! `pd experiment` and `pd report` as CI runs them: every experiment at
//! smoke scale on every suite it runs on gives a finite score in
//! every cell, a second run finds every cell done, a suite without data is
//! named with what to run, and the report holds each table, the paper's
//! numbers and the plots.

mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::{binary, repo_root, tempdir};
use serde_json::Value;

fn pd(args: &[&str]) -> Output {
    Command::new(binary("pd"))
        .args(args)
        .current_dir(repo_root())
        .output()
        .expect("running pd")
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Every cell result under `dir/experiment`, parsed.
fn cells(dir: &Path, experiment: &str) -> Vec<Value> {
    let mut found = Vec::new();
    for suite in std::fs::read_dir(dir.join(experiment)).unwrap() {
        for file in std::fs::read_dir(suite.unwrap().path()).unwrap() {
            found.push(
                serde_json::from_str(&std::fs::read_to_string(file.unwrap().path()).unwrap())
                    .unwrap(),
            );
        }
    }
    found
}

#[test]
fn every_smoke_experiment_scores_every_cell_and_the_report_holds_them() {
    let out = tempdir("experiments");
    let out_arg = out.to_str().unwrap();
    // (experiment, suites, cells: one test task per suite at smoke scale, seed 0)
    let runs: [(&str, &str, usize); 8] = [
        ("table1", "cheetah-dir,cheetah-vel,ant-dir,reach", 4 * 9),
        ("table2", "cheetah-vel", 2 * 3 * 3),
        ("guidance", "cheetah-dir,cheetah-vel,ant-dir,reach", 4 * 4),
        ("ood", "ant-dir-ood", 4),
        ("lambda", "cheetah-vel", 5),
        ("generator", "cheetah-vel,reach", 2 * 2),
        ("prompt-length", "cheetah-vel", 4 * 2),
        ("tuning-length", "cheetah-vel", 1 + 3 * 2 + 1),
    ];
    for (experiment, suites, count) in runs {
        let run = pd(&[
            "experiment",
            experiment,
            "--scale",
            "smoke",
            "--seeds",
            "0",
            "--suites",
            suites,
            "--out",
            out_arg,
        ]);
        assert!(run.status.success(), "{experiment}: {}", text(&run));
        if experiment == "prompt-length" {
            assert!(
                text(&run).contains(
                    "pre-training the cheetah-vel diffuser-k40: step 4 of 4, generative loss "
                ),
                "a pre-training says how it goes: {}",
                text(&run)
            );
        }
        let results = cells(&out, experiment);
        assert_eq!(results.len(), count, "{experiment}: one result per cell");
        for cell in &results {
            let returns = cell["returns"].as_array().unwrap();
            assert_eq!(returns.len(), 1, "one smoke episode: {cell}");
            assert!(
                cell["mean_return"].as_f64().is_some_and(f64::is_finite),
                "{experiment}: a finite score: {cell}"
            );
            assert!(
                cell["normalised"].as_f64().is_some_and(f64::is_finite),
                "{experiment}: the few-shot data has expert and random returns: {cell}"
            );
        }
    }
    // A tuned diffuser's cell keeps what its guided updates did; projected's are the two gradients together.
    for cell in cells(&out, "guidance") {
        let g = &cell["guidance"];
        let number = |key: &str| g[key].as_f64().unwrap_or_else(|| panic!("{key}: {cell}"));
        let (dm, dt, dt_max, angle_cos) = (
            number("dm_norm_median"),
            number("dt_norm_median"),
            number("dt_norm_max"),
            number("merged_dm_cosine"),
        );
        assert!(
            dt_max >= dt && (0.0..=1.0).contains(&number("dt_larger_share")),
            "{cell}"
        );
        match cell["cell"]["guidance"].as_str().unwrap() {
            "dm" => assert!(
                dm > 0.0 && dt == 0.0 && (angle_cos - 1.0).abs() < 1e-9,
                "{cell}"
            ),
            "dt" => assert!(dm == 0.0 && dt > 0.0, "{cell}"),
            _ => assert!(
                dm > 0.0 && dt > 0.0 && angle_cos.abs() <= 1.0 + 1e-9,
                "{cell}"
            ),
        }
    }
    let sizes: Vec<(String, u64)> = cells(&out, "table1")
        .iter()
        .filter(|c| c["cell"]["suite"] == "cheetah-vel" && !c["tuning"].is_null())
        .map(|c| {
            (
                c["cell"]["method"].as_str().unwrap().to_string(),
                c["tuning"]["tuned_parameters"].as_u64().unwrap(),
            )
        })
        .collect();
    assert!(
        sizes.contains(&("adaptor".into(), 13_488))
            && sizes.contains(&("soft-prompt".into(), 135))
            && sizes.contains(&("prompt-tuning-dt".into(), 135)),
        "{sizes:?}"
    );
    // The VAE is the widest that has no more weights than the diffuser's 146 055 (cheetah: 135 prompt values, 10 condition values).
    let generators: Vec<(String, u64)> = cells(&out, "generator")
        .iter()
        .filter(|c| c["cell"]["suite"] == "cheetah-vel")
        .map(|c| {
            (
                c["cell"]["generator"].as_str().unwrap().to_string(),
                c["tuning"]["tuned_parameters"].as_u64().unwrap(),
            )
        })
        .collect();
    let vae = generators
        .iter()
        .find(|(g, _)| g == "vae")
        .map(|g| g.1)
        .unwrap();
    assert!(
        generators.contains(&("diffusion".into(), 146_055)) && vae <= 146_055 && vae > 144_000,
        "{generators:?}"
    );

    // Each K* cell's prompts have K* tokens: its Prompt-DT copy reads that many and its diffuser makes that many.
    let lengths: Vec<u64> = cells(&out, "prompt-length")
        .iter()
        .map(|c| c["cell"]["prompt_len"].as_u64().unwrap())
        .collect();
    assert!(
        [2, 5, 10, 40]
            .iter()
            .all(|k| lengths.iter().filter(|&&l| l == *k).count() == 2),
        "{lengths:?}"
    );
    for k in [2, 10, 40] {
        let plm: Value = serde_json::from_str(
            &std::fs::read_to_string(
                out.join(format!(".work/cheetah-vel/prompt-dt-k{k}/config.json")),
            )
            .unwrap(),
        )
        .unwrap();
        let diffuser: Value = serde_json::from_str(
            &std::fs::read_to_string(
                out.join(format!(".work/cheetah-vel/diffuser-k{k}/config.json")),
            )
            .unwrap(),
        )
        .unwrap();
        assert_eq!(
            (
                plm["segments"]["prompt_len"].as_u64(),
                diffuser["model"]["prompt_len"].as_u64()
            ),
            (Some(k), Some(k))
        );
    }

    // Each tuning length is 1, 5 and 20 times smoke's 2 steps, for `dm` and `projected` both; the longest also at λ = 5.
    let mut lengths: Vec<(String, u64, String)> = cells(&out, "tuning-length")
        .iter()
        .filter(|c| c["cell"]["method"] == "prompt-diffuser")
        .map(|c| {
            (
                c["cell"]["guidance"].as_str().unwrap().to_string(),
                c["cell"]["tune_steps"].as_u64().unwrap(),
                c["cell"]["lambda"].to_string(),
            )
        })
        .collect();
    lengths.sort();
    assert_eq!(
        lengths,
        [
            ("dm", 2, "1.0"),
            ("dm", 10, "1.0"),
            ("dm", 40, "1.0"),
            ("projected", 2, "1.0"),
            ("projected", 10, "1.0"),
            ("projected", 40, "1.0"),
            ("projected", 40, "5.0")
        ]
        .map(|(g, n, l)| (g.to_string(), n, l.to_string()))
    );

    let again = pd(&[
        "experiment",
        "lambda",
        "--scale",
        "smoke",
        "--seeds",
        "0",
        "--out",
        out_arg,
    ]);
    assert!(
        again.status.success() && text(&again).contains("5 cells on cheetah-vel, 5 already done"),
        "{}",
        text(&again)
    );

    let no_data = tempdir("no-data");
    let ood = pd(&[
        "experiment",
        "ood",
        "--scale",
        "smoke",
        "--seeds",
        "0",
        "--data",
        no_data.to_str().unwrap(),
        "--out",
        no_data.join("results").to_str().unwrap(),
    ]);
    assert!(!ood.status.success());
    let message = text(&ood);
    assert!(
        message.contains("ant-dir-ood (4 cells not run)") && message.contains("ant-dir-ood/task"),
        "names the suite and the missing file: {message}"
    );

    let report = pd(&["report", out_arg]);
    assert!(report.status.success(), "{}", text(&report));
    let md = std::fs::read_to_string(out.join("REPORT.md")).unwrap();
    for needle in [
        "## Table 1",
        "| Sizes (paper) | - | - | - | 0.24K (0.0018%) | 13.49K (0.098%)",
        "| cheetah-vel (paper) | -127.7 ± 9.9 | -43.5 ± 3.4",
        "## Table 2",
        "## Guidance ablation",
        "## λ sweep",
        "## Generator ablation",
        "## Prompt length K*",
        "## Tuning length (cheetah-vel)",
        "- Tuned Prompt Diffuser (`projected`) beats Prompt-DT's expert prompts at every tuning length where `projected` is finished: **",
        "| cheetah-vel | Prompt Diffuser | ",
        "| suite | variant | λ | tuning steps | cells | ‖g_DM‖ | ‖g_DT‖ | ‖g_DT‖/‖g_DM‖ | largest ‖g_DT‖ | steps with ‖g_DT‖ > ‖g_DM‖ | cosine | projection fired | update's angle to g_DM | ‖∂L_DT/∂x⁰‖ | chain gain ‖g_DT‖/‖∂L_DT/∂x⁰‖ |",
        "| suite | diffusion | VAE | diffusion − VAE |",
        "Prompt Diffuser has the best average normalised score of the parameter-efficient methods: **",
        "Few-shot, Prompt Diffuser beats Prompt-DT with expert prompts and Prompt-Tuning DT: **",
        "![denoising](plots/denoising.png)",
    ] {
        assert!(md.contains(needle), "REPORT.md lacks {needle:?}:\n{md}");
    }
    // Table 2's diffusers were tuned on the initial prompt; a cell made before
    // that (no `init_gives_prompts`) is named as such in the report.
    let before_init = "were made before tuning drew x⁰ and y from the initial prompt";
    assert!(!md.contains(before_init), "{md}");
    let old_cell = std::fs::read_dir(out.join("table2/cheetah-vel"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            let v: Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
            v["init_gives_prompts"] == Value::Bool(true) && v["cell"]["init"] != v["cell"]["data"]
        })
        .expect("a Prompt Diffuser cell of Table 2 whose initialisation is not its data");
    let mut v: Value = serde_json::from_slice(&std::fs::read(&old_cell).unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("init_gives_prompts");
    std::fs::write(&old_cell, serde_json::to_vec(&v).unwrap()).unwrap();
    let report = pd(&["report", out_arg]);
    assert!(report.status.success(), "{}", text(&report));
    let marked = std::fs::read_to_string(out.join("REPORT.md")).unwrap();
    assert!(marked.contains(&format!("1 of the 6 Prompt Diffuser cells whose initialisation differs from their tuning data {before_init}")), "{marked}");
    // The cells record L_DT's pull on the prompt, so the chain's gain is a number.
    let update = md
        .lines()
        .find(|l| l.starts_with("| cheetah-vel | `projected` | 1 | 2 |"))
        .unwrap_or_else(|| panic!("no projected update row:\n{md}"));
    let columns: Vec<&str> = update.trim_end_matches(" |").split(" | ").collect();
    assert!(
        columns[13..]
            .iter()
            .all(|c| c.parse::<f64>().is_ok_and(|x| x > 0.0)),
        "{update}"
    );
    // The tuning-length section has a row per λ and length: smoke's 2 × 20 steps at λ = 5.
    assert!(
        md.contains("| cheetah-vel | `projected` | 5 | 40 | 1 |"),
        "{md}"
    );
    for plot in ["guidance.png", "lambda.png", "denoising.png"] {
        let bytes = std::fs::read(out.join("plots").join(plot)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{plot} is a PNG");
    }
    std::fs::remove_dir_all(&out).unwrap();
    std::fs::remove_dir_all(&no_data).ok();
}

/// `--jobs 2` runs cells side by side and gets the numbers one at a time
/// gets: the generator experiment, whose two VAE cells of a suite want the
/// same VAE pre-trained once.
#[test]
fn cells_side_by_side_give_the_numbers_of_cells_one_at_a_time() {
    let runs: Vec<(std::path::PathBuf, Vec<Value>)> = ["1", "2"]
        .into_iter()
        .map(|jobs| {
            let out = tempdir(&format!("jobs-{jobs}"));
            let run = pd(&[
                "experiment",
                "generator",
                "--scale",
                "smoke",
                "--seeds",
                "0,1",
                "--suites",
                "cheetah-vel",
                "--jobs",
                jobs,
                "--out",
                out.to_str().unwrap(),
            ]);
            assert!(run.status.success(), "--jobs {jobs}: {}", text(&run));
            let mut found = cells(&out, "generator");
            found.sort_by_key(|c| c["cell"].to_string());
            (out, found)
        })
        .collect();
    let numbers = |cells: &[Value]| -> Vec<String> {
        cells
            .iter()
            .map(|c| {
                format!(
                    "{} {} {} {}",
                    c["cell"], c["returns"], c["tuning"], c["guidance"]
                )
            })
            .collect()
    };
    assert_eq!(runs[0].1.len(), 4);
    assert_eq!(numbers(&runs[0].1), numbers(&runs[1].1));
    for (out, _) in &runs {
        std::fs::remove_dir_all(out).ok();
    }
    let zero = pd(&["experiment", "lambda", "--scale", "smoke", "--jobs", "0"]);
    assert!(
        !zero.status.success() && text(&zero).contains("--jobs"),
        "{}",
        text(&zero)
    );
}

#[test]
fn bad_arguments_get_clear_errors() {
    let out = pd(&["experiment", "table9"]);
    assert!(!out.status.success() && text(&out).contains("unknown experiment 'table9': expected one of table1, table2, guidance, ood, lambda, generator"), "{}", text(&out));
    let out = pd(&[
        "experiment",
        "table2",
        "--suites",
        "reach",
        "--scale",
        "smoke",
    ]);
    assert!(
        !out.status.success() && text(&out).contains("table2 runs on cheetah-vel, not on reach"),
        "{}",
        text(&out)
    );
    let empty = tempdir("empty-results");
    let out = pd(&["report", empty.to_str().unwrap()]);
    assert!(
        !out.status.success()
            && text(&out).contains("holds no cell results: run `pd experiment NAME --out"),
        "{}",
        text(&out)
    );
    let broken = empty.join("table1").join("cheetah-vel");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::write(broken.join("adaptor-task002-seed0.json"), "{\"cell\": 3}").unwrap();
    let out = pd(&["report", empty.to_str().unwrap()]);
    assert!(
        !out.status.success()
            && text(&out).contains("adaptor-task002-seed0.json")
            && text(&out).contains("not a cell result"),
        "{}",
        text(&out)
    );
    std::fs::remove_dir_all(&empty).unwrap();
}

/// The baselines' artefacts serve a real run: Soft Prompt's tuned prompts
/// through `pd-prompt --backend tuned`, and an Adaptor checkpoint through
/// `pd-policy`, across processes with the same returns as in one process.
#[test]
fn tuned_prompts_and_adaptors_serve_a_launched_run() {
    use pd_data::{Dataset, DatasetKey, Quality, dataset_path};
    use pd_model::baselines::{TuneSettings, adaptor, soft_prompt};
    let dir = tempdir("tuned-launch");
    let root = repo_root();
    let (plm, fewshot) = (
        root.join("data/checkpoints/cheetah-vel/prompt-dt"),
        root.join("data/fewshot"),
    );
    let suite = pd_sim::Suite::CheetahVel;
    let settings = TuneSettings {
        batch_size: 4,
        ..TuneSettings::paper(3, 0)
    };
    for task in [2, 7] {
        let key = DatasetKey::new(suite, task, Quality::Expert);
        let data = Dataset::load(&dataset_path(&fewshot, key), Some(key)).unwrap();
        let (prompt, _) = soft_prompt::tune(&plm, task, &data, &data, &settings).unwrap();
        prompt.save(&dir.join(format!("task{task:03}"))).unwrap();
        if task == 2 {
            adaptor::tune(&plm, task, &data, &settings, &dir.join("adaptor")).unwrap();
        }
    }
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let launch_file = dir.join("tuned.toml");
    let toml = |tasks: &str| {
        format!(
            "suite = \"cheetah-vel\"\ntasks = [{tasks}]\ncheck_in_process = true\n[policy]\nbackend = \"prompt-dt\"\ncheckpoint = {:?}\n[prompt]\nbackend = \"tuned\"\ncheckpoint = {:?}\ndata = {:?}\n",
            s(&dir.join("adaptor")),
            s(&dir),
            s(&fewshot)
        )
    };
    std::fs::write(&launch_file, toml("2, 7")).unwrap();
    let launched = pd(&[
        "launch",
        launch_file.to_str().unwrap(),
        "--no-viewer",
        "--json",
    ]);
    assert!(launched.status.success(), "{}", text(&launched));
    let report: Value = serde_json::from_slice(&launched.stdout).unwrap();
    assert_eq!(report["in_process_identical"], true, "{report}");
    std::fs::write(&launch_file, toml("15")).unwrap();
    let refused = pd(&["launch", launch_file.to_str().unwrap(), "--check"]);
    assert!(
        !refused.status.success()
            && text(&refused).contains("prompt.checkpoint")
            && text(&refused).contains("tuned prompt for task 15"),
        "{}",
        text(&refused)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A cpu-scale cell records the digest of the checkpoints it was made from;
/// once they change it is stale: not done for `pd experiment`, and left out
/// of the report's tables with the command that runs it again.
#[test]
fn cells_made_from_other_checkpoints_are_stale() {
    use pd_data::Quality;
    use pd_harness::experiment::{
        Budget, Cell, CellResult, Experiment, ExperimentConfig, Method, checkpoint_digest,
    };
    use pd_model::{GeneratorKind, Guidance, Scale};
    use pd_sim::Suite;

    let dir = tempdir("stale-cells");
    let checkpoints = dir.join("checkpoints");
    let model = |name: &str, bytes: &[u8]| {
        std::fs::create_dir_all(checkpoints.join("cheetah-vel").join(name)).unwrap();
        std::fs::write(
            checkpoints
                .join("cheetah-vel")
                .join(name)
                .join("model.safetensors"),
            bytes,
        )
        .unwrap();
    };
    model("prompt-dt", b"first weights");
    model("mt-orl", b"other weights");
    let digest = |scale| checkpoint_digest(&checkpoints, Suite::CheetahVel, scale).unwrap();
    let first = digest(Scale::Cpu);
    assert_eq!(first.as_ref().map(String::len), Some(16), "{first:?}");
    assert_eq!(
        digest(Scale::Smoke),
        None,
        "smoke cells use their run's own models"
    );
    std::fs::create_dir_all(checkpoints.join("cheetah-vel/diffuser-tuned/task002")).unwrap();
    assert_eq!(
        digest(Scale::Cpu),
        first,
        "only the suite's own checkpoints count, not tuned copies below them"
    );
    model("diffuser-guided", b"a diffuser no cell reads");
    assert_eq!(
        digest(Scale::Cpu),
        first,
        "a checkpoint beside them that no cell reads does not count"
    );
    model("diffuser-k3", b"the generator of K* = 3");
    assert_ne!(
        digest(Scale::Cpu),
        first,
        "a pre-trained generator the cells read counts"
    );
    std::fs::remove_dir_all(checkpoints.join("cheetah-vel/diffuser-k3")).unwrap();

    let config = ExperimentConfig {
        budget: Budget::for_scale(Scale::Cpu),
        data: "data/fewshot".into(),
        full_data: "datasets".into(),
        checkpoints: checkpoints.clone(),
        out: dir.join("results"),
    };
    let cell = Cell {
        experiment: Experiment::Table1,
        suite: Suite::CheetahVel,
        method: Method::PromptDtExpert,
        task: 2,
        seed: 0,
        init: Quality::Expert,
        data: Quality::Expert,
        guidance: Guidance::Projected,
        lambda: 1.0,
        zero_shot: false,
        generator: GeneratorKind::Diffusion,
        prompt_len: 5,
        tune_steps: None,
    };
    let result = CellResult {
        cell: cell.clone(),
        budget: config.budget,
        tuning: None,
        returns: vec![-90.0],
        mean_return: -90.0,
        expert_return: Some(-30.0),
        random_return: Some(-300.0),
        normalised: Some(77.8),
        tune_seconds: 0.0,
        eval_seconds: 1.0,
        checkpoints: first.clone(),
        guidance: None,
        init_gives_prompts: false,
    };
    let path = config.result_path(&cell);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, serde_json::to_vec(&result).unwrap()).unwrap();
    assert!(config.is_done(&cell, &first));

    model("prompt-dt", b"retrained weights");
    let second = digest(Scale::Cpu);
    assert_ne!(second, first, "new Prompt-DT weights, a new digest");
    assert!(
        !config.is_done(&cell, &second),
        "a cell of the old Prompt-DT is run again"
    );

    let report = pd(&[
        "report",
        dir.join("results").to_str().unwrap(),
        "--checkpoints",
        checkpoints.to_str().unwrap(),
        "--diffuser",
        "none",
    ]);
    assert!(report.status.success(), "{}", text(&report));
    let md = std::fs::read_to_string(dir.join("results/REPORT.md")).unwrap();
    assert!(md.contains("## Left out: stale cells") && md.contains("- table1 on cheetah-vel: 1 cells; `pd experiment table1 --suites cheetah-vel --scale cpu` runs them again."), "{md}");
    assert!(
        !md.contains("## Table 1"),
        "no table holds the stale cell:\n{md}"
    );

    // A current cell of 150 s of tuning and 30 s of evaluation: 3 minutes in the suite's time line.
    let current = CellResult {
        tune_seconds: 150.0,
        eval_seconds: 30.0,
        checkpoints: second,
        ..result
    };
    std::fs::write(&path, serde_json::to_vec(&current).unwrap()).unwrap();
    let report = pd(&[
        "report",
        dir.join("results").to_str().unwrap(),
        "--checkpoints",
        checkpoints.to_str().unwrap(),
        "--diffuser",
        "none",
    ]);
    assert!(report.status.success(), "{}", text(&report));
    let md = std::fs::read_to_string(dir.join("results/REPORT.md")).unwrap();
    assert!(md.contains("## Table 1") && md.contains("summed over them; shared models trained by the run itself, such as a pre-trained diffuser, come on top): cheetah-vel 3 min."), "{md}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A seed that a stopped run left part-done is not averaged over its few
/// tasks beside the complete seeds: the summary leaves it out and says so.
#[test]
fn a_part_done_seed_is_left_out_of_the_summary() {
    use pd_data::Quality;
    use pd_harness::experiment::{Budget, Cell, CellResult, Experiment, Method};
    use pd_harness::report::summarise;
    use pd_model::{GeneratorKind, Guidance, Scale};
    use pd_sim::Suite;

    let result = |task: usize, seed: u64, mean_return: f64| {
        let cell = Cell {
            experiment: Experiment::Table2,
            suite: Suite::CheetahVel,
            method: Method::PromptTuningDt,
            task,
            seed,
            init: Quality::Expert,
            data: Quality::Expert,
            guidance: Guidance::Projected,
            lambda: 1.0,
            zero_shot: false,
            generator: GeneratorKind::Diffusion,
            prompt_len: 5,
            tune_steps: None,
        };
        CellResult {
            cell,
            budget: Budget::for_scale(Scale::Cpu),
            tuning: None,
            returns: vec![mean_return],
            mean_return,
            expert_return: None,
            random_return: None,
            normalised: None,
            tune_seconds: 0.0,
            eval_seconds: 1.0,
            checkpoints: None,
            guidance: None,
            init_gives_prompts: true,
        }
    };
    let cells = [
        result(2, 0, -40.0),
        result(7, 0, -60.0),
        result(2, 1, -10.0),
    ];
    let refs: Vec<&CellResult> = cells.iter().collect();
    let summary = summarise(&refs).unwrap();
    assert_eq!(
        (
            summary.mean,
            summary.seeds,
            summary.partial_seeds,
            summary.cells
        ),
        (-50.0, 1, 1, 2),
        "seed 0's two tasks only: {summary:?}"
    );
    let both = [
        result(2, 0, -40.0),
        result(7, 0, -60.0),
        result(2, 1, -10.0),
        result(7, 1, -30.0),
    ];
    let summary = summarise(&both.iter().collect::<Vec<_>>()).unwrap();
    assert_eq!(
        (summary.mean, summary.seeds, summary.partial_seeds),
        (-35.0, 2, 0),
        "{summary:?}"
    );
}

/// Writes one tuning-length cell's result by hand, as `pd experiment` would,
/// into `dir/results`, with its checkpoints under `dir/checkpoints`.
fn write_tuning_cell(
    dir: &Path,
    method: pd_harness::experiment::Method,
    guidance: pd_model::Guidance,
    lambda: f64,
    tune_steps: Option<usize>,
    task: usize,
    mean_return: f64,
) {
    use pd_data::Quality;
    use pd_harness::experiment::{Budget, Cell, CellResult, Experiment, ExperimentConfig};
    use pd_model::{GeneratorKind, Scale};
    use pd_sim::Suite;

    let config = ExperimentConfig {
        budget: Budget::for_scale(Scale::Smoke),
        data: "data/fewshot".into(),
        full_data: "datasets".into(),
        checkpoints: dir.join("checkpoints"),
        out: dir.join("results"),
    };
    let cell = Cell {
        experiment: Experiment::TuningLength,
        suite: Suite::CheetahVel,
        method,
        task,
        seed: 0,
        init: Quality::Expert,
        data: Quality::Expert,
        guidance,
        lambda,
        zero_shot: false,
        generator: GeneratorKind::Diffusion,
        prompt_len: 5,
        tune_steps,
    };
    let result = CellResult {
        cell: cell.clone(),
        budget: config.budget,
        tuning: None,
        returns: vec![mean_return],
        mean_return,
        expert_return: None,
        random_return: None,
        normalised: None,
        tune_seconds: 0.0,
        eval_seconds: 1.0,
        checkpoints: None,
        guidance: None,
        init_gives_prompts: false,
    };
    let path = config.result_path(&cell);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, serde_json::to_vec(&result).unwrap()).unwrap();
}

/// `pd report` on hand-written tuning-length cells: the report, and the
/// cells of the row for `steps` split into its columns.
fn tuning_length_report(dir: &Path, steps: usize) -> (String, Vec<String>) {
    let report = pd(&[
        "report",
        dir.join("results").to_str().unwrap(),
        "--checkpoints",
        dir.join("checkpoints").to_str().unwrap(),
        "--diffuser",
        "none",
    ]);
    assert!(report.status.success(), "{}", text(&report));
    let md = std::fs::read_to_string(dir.join("results/REPORT.md")).unwrap();
    let row = md
        .lines()
        .find(|l| l.starts_with(&format!("| {steps} |")))
        .unwrap_or_else(|| panic!("no {steps}-step row:\n{md}"))
        .to_string();
    let columns = row
        .trim_end_matches(" |")
        .split(" | ")
        .map(str::to_string)
        .collect();
    (md, columns)
}

/// A tuning length that a stopped run left with `projected` finished and
/// `dm` part-done is compared with the expert prompts but not with `dm`,
/// whose column shows its count alone.
#[test]
fn a_part_done_tuning_length_column_is_left_out_alone() {
    use pd_harness::experiment::Method;
    use pd_model::Guidance;

    let dir = tempdir("part-done-length");
    for (task, expert, tuned) in [(2, -50.0, -20.0), (7, -70.0, -40.0)] {
        write_tuning_cell(
            &dir,
            Method::PromptDtExpert,
            Guidance::Projected,
            1.0,
            None,
            task,
            expert,
        );
        write_tuning_cell(
            &dir,
            Method::PromptDiffuser,
            Guidance::Projected,
            1.0,
            Some(10),
            task,
            tuned,
        );
    }
    write_tuning_cell(
        &dir,
        Method::PromptDiffuser,
        Guidance::Dm,
        1.0,
        Some(10),
        2,
        -90.0,
    );

    let (md, columns) = tuning_length_report(&dir, 10);
    assert_eq!(columns[1], "part-done: 1 of 2 cells", "{columns:?}");
    assert!(
        columns[2].starts_with("-30.0"),
        "projected's mean over both tasks: {columns:?}"
    );
    assert_eq!(
        columns[3], "-",
        "a part-done dm is compared with nothing: {columns:?}"
    );
    assert!(
        columns[4].starts_with("+30.00"),
        "projected − expert prompts: {columns:?}"
    );
    assert_eq!(
        columns[5], "part-done: 0 of 2 cells",
        "λ = 5 belongs to the longest length: {columns:?}"
    );
    assert!(md.contains("- `projected` beats `dm` at every tuning length where both are finished: **did not hold** (0 of 0 lengths"), "{md}");
    assert!(md.contains("expert prompts at every tuning length where `projected` is finished: **held** (1 of 1 lengths: 10 steps: +30.00"), "{md}");
    assert!(
        md.contains("- `projected` at λ = 5 is not finished"),
        "{md}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The second λ runs at the longest length only: shorter rows say so, and
/// at the longest it is compared with `dm` and with the expert prompts.
#[test]
fn the_second_lambda_is_judged_at_the_longest_tuning_length() {
    use pd_harness::experiment::Method;
    use pd_model::Guidance;

    let dir = tempdir("second-lambda");
    for (task, expert, dm, high) in [(2, -50.0, -60.0, -30.0), (7, -70.0, -80.0, -60.0)] {
        write_tuning_cell(
            &dir,
            Method::PromptDtExpert,
            Guidance::Projected,
            1.0,
            None,
            task,
            expert,
        );
        for steps in [2, 40] {
            write_tuning_cell(
                &dir,
                Method::PromptDiffuser,
                Guidance::Dm,
                1.0,
                Some(steps),
                task,
                dm,
            );
            write_tuning_cell(
                &dir,
                Method::PromptDiffuser,
                Guidance::Projected,
                1.0,
                Some(steps),
                task,
                dm,
            );
        }
        write_tuning_cell(
            &dir,
            Method::PromptDiffuser,
            Guidance::Projected,
            5.0,
            Some(40),
            task,
            high,
        );
    }

    let (_, short) = tuning_length_report(&dir, 2);
    assert_eq!(short[5..], ["not run", "-", "-"], "{short:?}");
    let (md, longest) = tuning_length_report(&dir, 40);
    assert!(
        longest[5].starts_with("-45.0"),
        "λ = 5's mean over both tasks: {longest:?}"
    );
    assert!(
        longest[6].starts_with("+25.00"),
        "λ = 5 − dm, (−45) − (−70): {longest:?}"
    );
    assert!(
        longest[7].starts_with("+15.00"),
        "λ = 5 − expert prompts, (−45) − (−60): {longest:?}"
    );
    assert!(md.contains("- At the longest tuning length, `projected` at λ = 5 beats `dm`: **held** (1 of 1 lengths: 40 steps: +25.00"), "{md}");
    assert!(
        md.contains("and Prompt-DT's expert prompts: **held** (1 of 1 lengths: 40 steps: +15.00"),
        "{md}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
