//! The README's commands as a user types them. Every `./target/release/…` line of its `bash`
//! blocks runs from a folder laid out like the checkout: the ones that read what the demo
//! leaves (its curves, both evaluations) run as written against the demo's runs shrunk to two
//! steps per stage on stand-in episodes; the ones that train, launch or sweep are checked to
//! resolve their configs as written (`--print-config`), since running them is the demo's and
//! the other tests' job. A new command the test does not know fails it.

use std::path::{Path, PathBuf};

use sampo_data::synth::{synth_episode, SynthSpec};
use sampo_tests::{assert_ok, command, repo, run_args};

/// The README's `bash` blocks, a command per entry: continuation lines joined, comments cut.
fn readme_commands() -> Vec<String> {
    let text = std::fs::read_to_string(repo().join("README.md")).unwrap();
    let mut commands = Vec::new();
    for block in text.split("```bash\n").skip(1) {
        let body = block.split("```").next().unwrap();
        for line in body.replace("\\\n", " ").lines() {
            let line = line.split(" #").next().unwrap().trim();
            if !line.is_empty() {
                commands.push(line.to_string());
            }
        }
    }
    commands
}

/// The demo's episodes, stood in for by synthetic ones at its size and action width: every
/// dataset of its mixture with three training episodes and one test episode.
fn stand_in_episodes(root: &Path) {
    let mixture: sampo_config::MixtureConfig = sampo_config::load_toml(&repo().join("configs/mixtures/metaworld_expert.toml")).unwrap();
    for (d, dataset) in mixture.datasets.iter().enumerate() {
        let dir = root.join(&dataset.name);
        std::fs::create_dir_all(&dir).unwrap();
        for e in 0..4 {
            let episode = synth_episode((d * 10 + e) as u64, &SynthSpec { frames: 32, size: 32, action_dim: 4, blocks: 1 });
            let split = if e == 0 { "test" } else { "train" };
            std::fs::write(dir.join(format!("{split}_eps_{e:08}.npz")), episode.to_npz().unwrap()).unwrap();
        }
    }
}

/// A folder laid out like the checkout, holding the demo's three runs trained for two steps each.
fn shrunk_demo() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for shared in ["target", "configs", "weights"] {
        std::os::unix::fs::symlink(repo().join(shared), dir.path().join(shared)).unwrap();
    }
    stand_in_episodes(&dir.path().join("runs/data/metaworld32"));
    let short = ["train.steps=2", "train.eval_every=2", "train.eval_batches=1", "train.checkpoint_every=0", "optim.warmup_steps=1"];
    let decoders = ["run_dir=runs/demo_decoders", "train.init_from=runs/demo_tokenizer", "train.decoders_only=true"];
    for (config, extra) in [("demo_tokenizer", &[][..]), ("demo_tokenizer", &decoders[..]), ("demo_transformer", &[][..])] {
        let mut args = vec!["--config".to_string(), format!("configs/runs/{config}.toml")];
        args.extend(short.iter().chain(extra).flat_map(|s| ["--set".to_string(), s.to_string()]));
        assert_ok(&run_args("sampo-train", &args, dir.path()), config);
    }
    dir
}

#[test]
fn every_readme_command_runs_as_written() {
    let demo = shrunk_demo();
    let mut ran = Vec::new();
    for line in readme_commands() {
        // `salloc -n 2 ./target/release/sampo-launch …`: the command inside.
        let Some(at) = line.find("./target/release/") else { continue };
        let words: Vec<&str> = line[at..].split_whitespace().collect();
        assert!(!line.contains(['"', '\'']), "quoting the test does not parse: {line}");
        let binary = words[0].trim_start_matches("./target/release/");
        let mut args: Vec<String> = words[1..].iter().map(|w| w.to_string()).collect();
        match binary {
            "sampo-eval" | "sampo-plot" => {}
            "sampo-train" | "sampo-launch" => args.push("--print-config".into()),
            "sampo-params" => {}
            other => panic!("a README command this test does not know how to run: {other} ({line})"),
        }
        let out = command(binary).args(&args).current_dir(demo.path()).output().unwrap();
        assert_ok(&out, &line);
        for written in outputs(binary, &args) {
            assert!(demo.path().join(&written).exists(), "{line}: no {}", written.display());
        }
        ran.push(binary.to_string());
    }
    for needed in ["sampo-eval", "sampo-plot", "sampo-train", "sampo-launch"] {
        assert!(ran.iter().any(|b| b == needed), "the README shows no {needed} command: {ran:?}");
    }
}

/// What a command says it writes: sampo-plot's `--out` PNG, sampo-eval's report in `--out`.
fn outputs(binary: &str, args: &[String]) -> Vec<PathBuf> {
    let out = args.iter().position(|a| a == "--out").map(|i| PathBuf::from(&args[i + 1]));
    match (binary, out) {
        ("sampo-plot", Some(png)) => vec![png],
        ("sampo-eval", Some(dir)) => vec![dir.join("report.json"), dir.join("grid.png")],
        _ => vec![],
    }
}
