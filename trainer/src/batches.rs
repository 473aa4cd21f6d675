//! The steps' micro-batches, prepared ahead of the step that trains on them.
//!
//! Preparing a transformer batch means tokenizing its clips, a long run of small kernels on
//! the GPU. Queued on the training thread's stream they would run after the step before, and
//! their host time would add to the step's; prepared ahead, a thread of their own queues them
//! on a stream of its own, so they run beside the step. A batch is finished on the device
//! before it is handed over, so the training stream never reads a half-written one; it is
//! dropped after its step, whose read-back of the gradient norm comes after everything that
//! reads it, so its memory is never handed out again while the training stream needs it.
//! What the side stream reads that the training stream wrote (the frozen tokenizer's weights)
//! is finished before the thread starts.

use std::ops::Range;
use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::JoinHandle;
use std::time::Instant;

use burn::tensor::Device;
use sampo_data::loader::Prefetcher;

use crate::stage::Objective;

/// Each step's micro-batches, in order.
pub struct BatchStream<O: Objective> {
    source: Source<O>,
}

enum Source<O: Objective> {
    /// From a thread that prepares up to two steps ahead.
    Ahead { rx: Option<Receiver<anyhow::Result<Vec<O::Batch>>>>, thread: Option<JoinHandle<()>> },
    /// Prepared on the calling thread when asked for.
    OnDemand { objective: O, loader: Prefetcher, micro: usize, left: Range<u64> },
}

impl<O: Objective> BatchStream<O> {
    /// The batches of `steps`: each step's clips from `loader`, cut into micro-batches of
    /// `micro` clips, each prepared by `objective`; with `ahead`, on a thread of their own from
    /// now on, whose work on `device` (the objective's, the training device without autodiff)
    /// is waited for before each hand-over.
    pub fn new(objective: O, loader: Prefetcher, micro: usize, steps: Range<u64>, device: Device, ahead: bool) -> Self {
        if !ahead {
            return BatchStream { source: Source::OnDemand { objective, loader, micro, left: steps } };
        }
        sampo_ops::device::sync_queued(&device);
        let (tx, rx) = sync_channel(1);
        let thread = std::thread::Builder::new()
            .name("batches".into())
            .spawn(move || {
                sampo_ops::device::use_side_stream(&device);
                for _ in steps {
                    let batches = prepare(&objective, &loader, micro);
                    sampo_ops::device::sync_queued(&device);
                    let failed = batches.is_err();
                    if tx.send(batches).is_err() || failed {
                        return;
                    }
                }
            })
            .expect("starting the batch thread");
        BatchStream { source: Source::Ahead { rx: Some(rx), thread: Some(thread) } }
    }

    /// The next step's micro-batches, and the seconds this waited for them (the loader's
    /// share of the step, and the preparation's unless it ran ahead and kept up).
    pub fn next_step(&mut self) -> anyhow::Result<(Vec<O::Batch>, f64)> {
        let wait = Instant::now();
        let batches = match &mut self.source {
            Source::OnDemand { objective, loader, micro, left } => match left.next() {
                Some(_) => prepare(objective, loader, *micro),
                None => anyhow::bail!("no batch left to prepare"),
            },
            Source::Ahead { rx, thread } => match rx.as_ref().expect("an open stream").recv() {
                Ok(batches) => batches,
                // The thread ended without sending: it panicked (its panic is this thread's),
                // or the steps ran out.
                Err(_) => match thread.take().map(JoinHandle::join) {
                    Some(Err(panic)) => std::panic::resume_unwind(panic),
                    _ => anyhow::bail!("no batch left to prepare"),
                },
            },
        };
        Ok((batches?, wait.elapsed().as_secs_f64()))
    }
}

/// One step's micro-batches (queued on this thread's stream).
fn prepare<O: Objective>(objective: &O, loader: &Prefetcher, micro: usize) -> anyhow::Result<Vec<O::Batch>> {
    Ok(loader.next()?.chunks(micro).map(|c| objective.prepare(c)).collect())
}

impl<O: Objective> Drop for BatchStream<O> {
    fn drop(&mut self) {
        if let Source::Ahead { rx, thread } = &mut self.source {
            // A thread blocked on sending sees the channel closed and stops; one preparing
            // finishes that batch first. Joining it keeps its kernels from outliving the run.
            drop(rx.take());
            if let Some(thread) = thread.take() {
                let _ = thread.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use burn::nn::Linear;
    use burn::prelude::*;
    use sampo_config::Stage;
    use sampo_data::loader::{read_step, StreamSpec};
    use sampo_data::synth::{synth_episode, SynthSpec};
    use sampo_data::{Clip, MixtureIndex, Split};

    use super::*;
    use crate::tally::Tally;
    use crate::LossParts;

    /// Prepares a clip as the sum of its pixels (so batches compare by value); panics on its
    /// `panic_at`-th micro-batch.
    #[derive(Clone)]
    struct Sums {
        panic_at: Option<usize>,
        prepared: Arc<std::sync::atomic::AtomicUsize>,
    }

    impl Objective for Sums {
        type Model = Linear;
        type Batch = Vec<f32>;
        const STAGE: Stage = Stage::Tokenizer;
        fn prepare(&self, clips: &[Clip]) -> Vec<f32> {
            let n = self.prepared.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            assert_ne!(Some(n), self.panic_at, "micro-batch {n} is unpreparable");
            clips.iter().map(|c| c.frames.iter().sum()).collect()
        }
        fn loss(&self, _: &Linear, _: &Vec<f32>) -> (Tensor<1>, LossParts) {
            unreachable!("only prepared here")
        }
        fn evaluate(&self, _: &Linear, _: &[Vec<Clip>]) -> Tally {
            unreachable!("only prepared here")
        }
    }

    fn sums(panic_at: Option<usize>) -> Sums {
        Sums { panic_at, prepared: Arc::default() }
    }

    const STEPS: std::ops::Range<u64> = 3..9;

    /// Three episodes of one dataset in `dir`, indexed; the stream of 4-clip batches over them.
    fn mixture(dir: &std::path::Path) -> (Arc<MixtureIndex>, StreamSpec) {
        std::fs::create_dir_all(dir.join("a")).unwrap();
        for e in 0..3u64 {
            let episode = synth_episode(e, &SynthSpec { frames: 8, size: 16, action_dim: 2, blocks: 1 });
            std::fs::write(dir.join(format!("a/train_eps_{e:08}.npz")), episode.to_npz().unwrap()).unwrap();
        }
        let mixture: sampo_config::MixtureConfig = toml::from_str("[[datasets]]\nname = \"a\"\nweight = 1\n").unwrap();
        let index = Arc::new(MixtureIndex::build(dir.to_str().unwrap(), &mixture).unwrap());
        (index, StreamSpec { split: Split::Train, seed: 5, slots: 0..4, seq_len: 4, image_size: 16, action_dim: 2 })
    }

    fn stream(index: &Arc<MixtureIndex>, spec: &StreamSpec, objective: Sums, ahead: bool) -> BatchStream<Sums> {
        let loader = Prefetcher::spawn(index.clone(), spec.clone(), STEPS, 1);
        BatchStream::new(objective, loader, 2, STEPS, Device::flex(), ahead)
    }

    /// Prepared ahead or on demand, every step's micro-batches are its clips, in order.
    #[test]
    fn both_ways_hand_over_each_step_s_clips_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let (index, spec) = mixture(dir.path());
        let want: Vec<Vec<Vec<f32>>> =
            STEPS.map(|step| read_step(&index, &spec, step).unwrap().chunks(2).map(|c| c.iter().map(|c| c.frames.iter().sum()).collect()).collect()).collect();
        for ahead in [false, true] {
            let mut batches = stream(&index, &spec, sums(None), ahead);
            let got: Vec<_> = STEPS.map(|_| batches.next_step().unwrap().0).collect();
            assert_eq!(got, want, "ahead: {ahead}");
            assert_eq!(batches.next_step().unwrap_err().to_string(), "no batch left to prepare", "ahead: {ahead}");
        }
    }

    /// A panic while preparing ahead comes back on the thread that asks for that step's batch,
    /// after the steps before it; dropping a stream whose thread is still ahead joins it.
    #[test]
    fn a_panic_ahead_is_the_asking_thread_s_and_dropping_joins() {
        let dir = tempfile::tempdir().unwrap();
        let (index, spec) = mixture(dir.path());
        // Micro-batch 5 is step 2's second (two per step).
        let mut batches = stream(&index, &spec, sums(Some(5)), true);
        for _ in 0..2 {
            batches.next_step().unwrap();
        }
        let panic = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| batches.next_step())).expect_err("the thread's panic");
        let message = panic.downcast_ref::<String>().cloned().unwrap_or_default();
        assert!(message.contains("micro-batch 5 is unpreparable"), "{message}");

        let objective = sums(None);
        let mut early = stream(&index, &spec, objective.clone(), true);
        early.next_step().unwrap();
        drop(early);
        let prepared = objective.prepared.load(std::sync::atomic::Ordering::SeqCst);
        std::thread::sleep(std::time::Duration::from_millis(50));
        assert_eq!(objective.prepared.load(std::sync::atomic::Ordering::SeqCst), prepared, "the thread prepared on after the drop");
        // The step handed over, one in the channel and one in the thread's hand: 2 each.
        assert!(prepared <= 6, "it ran more than two steps ahead: {prepared}");
    }
}
