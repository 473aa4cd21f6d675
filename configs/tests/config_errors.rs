//! Every bad config names its file and key; the shipped configs all load.

use std::path::{Path, PathBuf};

use sampo_config::RunConfig;

fn configs() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn load(run: &str, overrides: &[&str]) -> Result<RunConfig, String> {
    let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    RunConfig::load(&configs().join("runs").join(run), &overrides).map_err(|e| e.to_string())
}

#[test]
fn shipped_run_configs_load() {
    let runs = ["tiny_tokenizer.toml", "tiny_transformer.toml", "gpu_S_transformer.toml", "demo_tokenizer.toml", "demo_transformer.toml"];
    let recipe = ["metaworld_tokenizer.toml", "metaworld_transformer.toml"];
    for run in runs.into_iter().chain(recipe) {
        load(run, &[]).unwrap_or_else(|e| panic!("{run}: {e}"));
    }
}

#[test]
fn a_component_file_named_by_an_override_takes_later_overrides_of_its_keys() {
    let tokenizer = configs().join("tokenizer/64px.toml");
    let config = load("tiny_tokenizer.toml", &[&format!("tokenizer={}", tokenizer.display()), "tokenizer.beta=0.5"]).unwrap();
    assert_eq!((&config.tokenizer.channels[..], config.tokenizer.beta), ([128, 256, 512].as_slice(), 0.5));
}

#[test]
fn unknown_key_names_file_and_key() {
    let err = load("tiny_tokenizer.toml", &["train.stepz=3"]).unwrap_err();
    assert!(err.contains("tiny_tokenizer.toml: train.stepz: unknown field `stepz`"), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
}

#[test]
fn unknown_key_inside_a_component_file_names_that_file() {
    let err = load("tiny_transformer.toml", &["model.dept=3"]).unwrap_err();
    assert!(err.contains("model/tiny.toml"), "{err}");
    assert!(err.contains("unknown field `dept`"), "{err}");
}

#[test]
fn wrong_type_names_the_key() {
    let err = load("tiny_tokenizer.toml", &["optim.lr=\"fast\""]).unwrap_err();
    assert!(err.contains("tiny_tokenizer.toml: optim.lr: invalid type: string"), "{err}");
}

#[test]
fn scale_larger_than_latent_is_refused() {
    let err = load("tiny_tokenizer.toml", &["tokenizer.future_scales=[1,2,32]"]).unwrap_err();
    assert!(err.contains("tokenizer/tiny.toml: future_scales[2]: scale 32 is larger than the latent 16×16"), "{err}");
}

#[test]
fn context_frames_must_be_below_sequence_length() {
    let err = load("tiny_tokenizer.toml", &["data.context_frames=4"]).unwrap_err();
    assert!(err.contains("data.context_frames: must be in [1, sequence_length = 4), found 4"), "{err}");
}

#[test]
fn width_must_split_into_heads() {
    let err = load("tiny_transformer.toml", &["model.heads=3"]).unwrap_err();
    assert!(err.contains("model/tiny.toml: width: width 128 is not divisible by heads 3"), "{err}");
}

#[test]
fn mixture_weights_summing_to_zero_are_refused() {
    let err = load("tiny_tokenizer.toml", &["data.mixture.datasets=[{name=\"a\",weight=0.0},{name=\"b\",weight=0.0}]"]).unwrap_err();
    assert!(err.contains("mixtures/synthetic.toml: datasets: weights sum to 0"), "{err}");
}

#[test]
fn paper_configs_resolve_the_scaling_rule() {
    for (size, depth, width) in [("S", 12, 768), ("B", 16, 1024), ("L", 20, 1280)] {
        let text = std::fs::read_to_string(configs().join(format!("model/{size}.toml"))).unwrap();
        let cfg: sampo_config::TransformerConfig = toml::from_str(&text).unwrap();
        assert_eq!((cfg.depth, cfg.width(), cfg.heads()), (depth, width, depth));
        assert!((cfg.dropout() - 0.1 * depth as f64 / 24.0).abs() < 1e-12);
    }
    let text = std::fs::read_to_string(configs().join("tokenizer/64px.toml")).unwrap();
    let tok: sampo_config::TokenizerConfig = toml::from_str(&text).unwrap();
    assert_eq!((tok.latent_size(), tok.context_tokens(), tok.future_tokens()), (16, 680, 91));
    let _ = Path::new(".");
}

#[test]
fn bad_augmentation_ranges_are_named() {
    let err = load("tiny_tokenizer.toml", &["data.augment.crop_scale=[0.9, 0.5]"]).unwrap_err();
    assert!(err.contains("data.augment.crop_scale: must satisfy 0 < lo <= hi <= 1"), "{err}");
    let err = load("tiny_tokenizer.toml", &["data.augment.brightness=1.5"]).unwrap_err();
    assert!(err.contains("data.augment.brightness: must be in [0, 1)"), "{err}");
    let err = load("tiny_tokenizer.toml", &["data.augment.hue=0.1"]).unwrap_err();
    assert!(err.contains("unknown field `hue`"), "{err}");
}

#[test]
fn device_and_precision_are_checked() {
    let err = load("tiny_tokenizer.toml", &["device=\"gpu0\""]).unwrap_err();
    assert!(err.contains("device: `gpu0`: expected cpu, flex, cuda, cuda:N or libtorch-cpu"), "{err}");
    let err = load("tiny_transformer.toml", &["train.precision=\"bf16\""]).unwrap_err();
    assert!(err.contains("train.precision: bf16 is for a GPU"), "{err}");
    let err = load("tiny_tokenizer.toml", &["train.precision=\"bf16\""]).unwrap_err();
    assert!(err.contains("train.precision: bf16 is for a GPU"), "{err}");
    for run in ["tiny_transformer.toml", "tiny_tokenizer.toml"] {
        assert!(load(run, &["device=\"cuda:1\"", "train.precision=\"bf16\""]).is_ok(), "{run}");
        assert!(load(run, &["device=\"cuda\"", "train.cuda_graphs=true"]).is_ok(), "{run}");
        let err = load(run, &["device=\"libtorch-cpu\"", "train.cuda_graphs=true"]).unwrap_err();
        assert!(err.contains("train.cuda_graphs: is for a GPU (device = \"cuda\")"), "{err}");
    }
    let err = load("tiny_transformer.toml", &["device=\"flex\"", "train.activation_checkpointing=\"blocks\""]).unwrap_err();
    assert!(err.contains("train.activation_checkpointing: blocks needs a LibTorch device"), "{err}");
    let err = load("tiny_transformer.toml", &["train.activation_checkpointing=\"layers\""]).unwrap_err();
    assert!(err.contains("`layers`: expected none or blocks"), "{err}");
    for run in ["tiny_transformer.toml", "tiny_tokenizer.toml"] {
        assert!(load(run, &["train.activation_checkpointing=\"blocks\""]).is_ok(), "{run}");
    }
    let err = load("tiny_transformer.toml", &["train.gpu_reduce=\"gloo\""]).unwrap_err();
    assert!(err.contains("train.gpu_reduce: `gloo`: expected nccl or host"), "{err}");
}

/// `--set data.mixture=FILE` swaps in another mixture file, and its errors name that file.
#[test]
fn a_mixture_file_can_be_set_on_the_command_line() {
    let oxe = configs().join("mixtures/oxe_pretrain.toml");
    let cfg = load("tiny_tokenizer.toml", &[&format!("data.mixture={}", oxe.display())]).unwrap();
    assert_eq!(cfg.data.mixture.datasets.len(), 43);
    // The same mixture read as Open X-Embodiment publishes it: the same weights, 42 of the 43
    // datasets as RLDS.
    let rlds = configs().join("mixtures/oxe_pretrain_rlds.toml");
    let as_rlds = load("tiny_tokenizer.toml", &[&format!("data.mixture={}", rlds.display())]).unwrap().data.mixture;
    assert_eq!(as_rlds.normalised_weights(), cfg.data.mixture.normalised_weights());
    assert_eq!(as_rlds.datasets.iter().filter(|d| d.source.format() == sampo_config::DataFormat::Rlds).count(), 42);
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[[datasets]]\nname = \"x\"\nweight = 1\nformat = \"rlds\"\n").unwrap();
    let err = load("tiny_tokenizer.toml", &[&format!("data.mixture={}", bad.display())]).unwrap_err();
    assert!(err.contains("bad.toml: datasets[0].rlds: format = \"rlds\" needs"), "{err}");
}

/// A stage's own keys go with it: a transformer run needs its model and tokenizer checkpoint,
/// a tokenizer run takes neither; the run's `config.json` round trip keeps them.
#[test]
fn stage_keys_go_with_their_stage() {
    let path = configs().join("runs/tiny_transformer.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let without: String = text.lines().filter(|l| !l.starts_with("tokenizer_checkpoint")).map(|l| format!("{l}\n")).collect();
    let err = RunConfig::from_toml_str(&path, &without, path.parent().unwrap(), &[]).unwrap_err().to_string();
    assert!(err.ends_with("tiny_transformer.toml: tokenizer_checkpoint: stage `transformer` needs the checkpoint of a trained tokenizer"), "{err}");
    let err = load("tiny_transformer.toml", &["stage=tokenizer"]).unwrap_err();
    assert!(err.contains("model: a `model` (table or file) is for stage `transformer`"), "{err}");
    let err = load("tiny_tokenizer.toml", &["tokenizer_checkpoint=runs/x"]).unwrap_err();
    assert!(err.contains("tiny_tokenizer.toml: tokenizer_checkpoint: is for stage `transformer`"), "{err}");

    let cfg = load("tiny_transformer.toml", &[]).unwrap();
    let json = serde_json::to_value(&cfg).unwrap();
    assert_eq!((json["stage"].as_str(), json["tokenizer_checkpoint"].as_str()), (Some("transformer"), Some("runs/tiny_tokenizer")));
    assert_eq!(json["model"]["depth"], serde_json::json!(cfg.stage.model().unwrap().depth));
    assert_eq!(serde_json::from_value::<RunConfig>(json).unwrap(), cfg);
}

/// A dataset's `format` and `[datasets.rlds]` table agree, and the tokenizer has a stage.
#[test]
fn format_and_layout_agree_and_channels_are_listed() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[[datasets]]\nname = \"x\"\nweight = 1\n[datasets.rlds]\nversion = \"1\"\nimage = \"i\"\naction = [\"a\"]\n").unwrap();
    let err = load("tiny_tokenizer.toml", &[&format!("data.mixture={}", bad.display())]).unwrap_err();
    assert!(err.contains("bad.toml: datasets[0].format: an [datasets.rlds] table needs format = \"rlds\""), "{err}");
    let err = load("tiny_tokenizer.toml", &["tokenizer.channels=[]"]).unwrap_err();
    assert!(err.contains("tokenizer/tiny.toml: channels: must list at least one stage"), "{err}");
}

/// `train.decoders_only` keeps a tokenizer's codes: it needs the weights to keep, no weight
/// decay, and the tokenizer stage.
#[test]
fn decoders_only_is_a_tokenizer_fine_tune_without_decay() {
    let init = "train.init_from=\"runs/tok\"";
    load("tiny_tokenizer.toml", &["train.decoders_only=true", init]).unwrap();
    let refusals: [(&str, &[&str], &str); 3] = [
        ("tiny_tokenizer.toml", &[], "needs train.init_from"),
        ("tiny_tokenizer.toml", &[init, "optim.weight_decay=0.01"], "needs optim.weight_decay = 0"),
        ("tiny_transformer.toml", &[init, "optim.weight_decay=0"], "is for the tokenizer stage"),
    ];
    for (run, overrides, says) in refusals {
        let err = load(run, &[&["train.decoders_only=true"][..], overrides].concat()).unwrap_err();
        assert!(err.contains(&format!("{run}: train.decoders_only: {says}")), "{err}");
    }
}

/// `--print-config`'s TOML loads back to the config it was printed from, for every shipped run.
#[test]
fn a_printed_config_loads_back_to_itself() {
    for run in ["tiny_tokenizer.toml", "tiny_transformer.toml", "demo_tokenizer.toml", "demo_transformer.toml", "metaworld_tokenizer.toml"] {
        let cfg = load(run, &[]).unwrap();
        let text = cfg.to_toml();
        let back = RunConfig::from_toml_str("printed.toml", &text, Path::new("."), &[]).unwrap_or_else(|e| panic!("{run}: {e}\n{text}"));
        assert_eq!(back, cfg, "{run}");
    }
}
