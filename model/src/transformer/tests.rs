//! Tests of `transformer.rs`, beside it so that the module itself reads as the code alone.

use super::*;
use burn::tensor::Distribution;

fn configs() -> (TransformerConfig, TokenizerConfig) {
    let model: TransformerConfig = toml::from_str("depth = 1\nwidth = 32\nheads = 2\ndropout = 0.0\naction_dim = 3\n").unwrap();
    let tok: TokenizerConfig = toml::from_str(
        "image_size = 16\nchannels = [8, 8]\nnorm_groups = 8\nembed_dim = 4\ncodebook_size = 11\n\
         context_scales = [1, 2, 4, 8]\nfuture_scales = [1, 2, 3]\ncross_attn_heads = 2\n",
    )
    .unwrap();
    (model, tok)
}

fn batch(device: &Device) -> TransformerBatch {
    let r = |shape: [usize; 4]| Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), device);
    TransformerBatch {
        context_f_hat: r([1, 1, 64, 4]),
        teacher_forcing: r([1, 2, 13, 4]),
        actions: Tensor::random([1, 2, 3], Distribution::Normal(0.0, 1.0), device),
        targets: Tensor::zeros([1, 28], device),
        rewards: None,
        prompt: None,
    }
}

fn logits(model: &SampoTransformer, b: &TransformerBatch) -> Vec<f32> {
    model.forward(b).0.into_data().convert::<f32>().try_into_vec().unwrap()
}

/// Token `i` of the 28 future tokens (2 frames × [1, 4, 9]) changed its logits.
fn changed(a: &[f32], b: &[f32], vocab: usize) -> Vec<bool> {
    a.chunks(vocab).zip(b.chunks(vocab)).map(|(x, y)| x.iter().zip(y).any(|(p, q)| (p - q).abs() > 1e-6)).collect()
}

fn prompt_model(device: &Device) -> SampoTransformer {
    let (mut cfg, tok) = configs();
    cfg.motion_prompt = true;
    transformer(&cfg, &tok, device)
}

fn with_prompt(b: &TransformerBatch, keep: Vec<bool>, device: &Device) -> TransformerBatch {
    let f_hat = Tensor::<3>::random([keep.len(), 64, 4], Distribution::Normal(0.0, 1.0), device);
    TransformerBatch { prompt: Some(PromptBatch { f_hat, keep }), ..b.clone() }
}

fn close(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5 * (1.0 + x.abs()))
}

/// A withheld prompt (what dropout 1.0 gives every sample) leaves
/// the loss of the same weights without the prompt slot; a kept one changes every prediction.
#[test]
fn withheld_prompt_equals_the_model_without_the_slot() {
    let device = Device::flex();
    let with_slot = prompt_model(&device);
    let mut without = with_slot.clone();
    (without.separator, without.prompt_marker) = (None, None);
    let base = batch(&device);
    let dropped = with_prompt(&base, vec![false], &device);
    let kept = TransformerBatch { prompt: dropped.prompt.clone().map(|p| PromptBatch { keep: vec![true], ..p }), ..base.clone() };
    let loss = |m: &SampoTransformer, b: &TransformerBatch| -> f32 { m.loss(b).total().into_scalar() };
    let (l_drop, l_none) = (loss(&with_slot, &dropped), loss(&without, &base));
    assert!((l_drop - l_none).abs() <= 1e-5 * l_none.abs(), "{l_drop} vs {l_none}");
    assert!(close(&logits(&with_slot, &dropped), &logits(&without, &base)));
    // No prompt at all on the prompted model is the withheld prompt.
    assert!(close(&logits(&with_slot, &base), &logits(&with_slot, &dropped)));
    // The loss moves by ~1e-4 of either sign, which can land within its rounding of the
    // withheld one's; every future token's logits move by more than 5e-5, so those are compared.
    let moved = changed(&logits(&with_slot, &kept), &logits(&with_slot, &dropped), 11);
    assert!(moved.iter().all(|m| *m), "a kept prompt reaches every future token: {moved:?}");
}

/// A prompted model given no prompts keeps the mask hiding its slot: a second forward
/// uploads nothing (what a recorded CUDA graph needs), and the kept mask serves a batch of
/// another size.
#[test]
fn a_batch_without_prompts_reuses_its_mask() {
    let device = Device::flex();
    let model = prompt_model(&device);
    let base = batch(&device);
    let first = logits(&model, &base);
    let again = sampo_ops::graph::refusing_uploads(|| logits(&model, &base));
    assert_eq!(again, first);
    let dropped = with_prompt(&base, vec![false], &device);
    assert!(close(&logits(&model, &dropped), &first), "the kept mask is the withheld prompt's");
    let two = TransformerBatch {
        context_f_hat: Tensor::cat(vec![base.context_f_hat.clone(); 2], 0),
        teacher_forcing: Tensor::cat(vec![base.teacher_forcing.clone(); 2], 0),
        actions: Tensor::cat(vec![base.actions.clone(); 2], 0),
        targets: Tensor::cat(vec![base.targets.clone(); 2], 0),
        ..base.clone()
    };
    let both = sampo_ops::graph::refusing_uploads(|| logits(&model, &two));
    assert!(close(&both[..first.len()], &first) && close(&both[first.len()..], &first));
}

/// Dropout is per sample inside one batch (one sequence length for all).
#[test]
fn prompt_dropout_is_per_sample() {
    let device = Device::flex();
    let model = prompt_model(&device);
    let r = |shape: [usize; 4]| Tensor::<4>::random(shape, Distribution::Normal(0.0, 1.0), &device);
    let two = TransformerBatch {
        context_f_hat: r([2, 1, 64, 4]),
        teacher_forcing: r([2, 2, 13, 4]),
        actions: Tensor::random([2, 2, 3], Distribution::Normal(0.0, 1.0), &device),
        targets: Tensor::zeros([2, 28], &device),
        rewards: None,
        prompt: None,
    };
    let mixed = with_prompt(&two, vec![true, false], &device);
    let pick = |b: &TransformerBatch, i: usize| {
        let p = b.prompt.as_ref().unwrap();
        TransformerBatch {
            context_f_hat: b.context_f_hat.clone().slice(i..i + 1),
            teacher_forcing: b.teacher_forcing.clone().slice(i..i + 1),
            actions: b.actions.clone().slice(i..i + 1),
            targets: b.targets.clone().slice(i..i + 1),
            rewards: None,
            prompt: Some(PromptBatch { f_hat: p.f_hat.clone().slice(i..i + 1), keep: vec![p.keep[i]] }),
        }
    };
    let both = logits(&model, &mixed);
    let half = both.len() / 2;
    assert!(close(&both[..half], &logits(&model, &pick(&mixed, 0))));
    assert!(close(&both[half..], &logits(&model, &pick(&mixed, 1))));
}

#[test]
fn block_causal_wiring_hides_later_scales_and_frames() {
    let device = Device::flex();
    let (cfg, tok) = configs();
    let model = transformer(&cfg, &tok, &device);
    let base = batch(&device);
    let before = logits(&model, &base);

    // Perturb frame 1's scale-3 inputs (teacher-forcing rows 4..13 of frame 1).
    let mut b = base.clone();
    let noise = Tensor::<4>::random([1, 1, 9, 4], Distribution::Normal(0.0, 1.0), &device);
    b.teacher_forcing = b.teacher_forcing.clone().slice_assign([0..1, 1..2, 4..13, 0..4], noise);
    let hit = changed(&before, &logits(&model, &b), 11);
    assert!(hit[..14].iter().all(|c| !c), "frame 0 must not see frame 1: {hit:?}");
    assert!(hit[14..19].iter().all(|c| !c), "frame 1's scales 1-2 must not see its scale 3 inputs: {hit:?}");
    assert!(hit[19..].iter().all(|c| *c), "scale 3 sees its own inputs (bidirectional within a scale)");

    // Frame 1's action reaches frame 1 only.
    let mut b = base.clone();
    b.actions = b.actions.clone().slice_assign([0..1, 1..2, 0..3], Tensor::ones([1, 1, 3], &device));
    let hit = changed(&before, &logits(&model, &b), 11);
    assert!(hit[..14].iter().all(|c| !c) && hit[14..].iter().all(|c| *c), "{hit:?}");

    // Every future token sees the context.
    let mut b = base.clone();
    b.context_f_hat = b.context_f_hat.clone().add_scalar(1.0);
    assert!(changed(&before, &logits(&model, &b), 11).iter().all(|c| *c));
}
