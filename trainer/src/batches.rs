//! The steps' micro-batches, prepared ahead of the step that trains on them.
//!
//! Preparing a transformer batch means tokenizing its clips, a few hundred small kernels on
//! the GPU. Queued on the training thread's stream they would run after the step before, and
//! their host time would add to the step's; prepared ahead, a thread of their own queues them
//! on a stream of its own, so they run beside the step. A batch is finished on the device
//! before it is handed over, so the training stream never reads a half-written one; it is
//! dropped after its step, whose read-back of the gradient norm comes after everything that
//! reads it, so its memory is never handed out again while the training stream needs it.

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
    OnDemand { objective: O, loader: Prefetcher, micro: usize, device: Device },
}

impl<O: Objective> BatchStream<O> {
    /// The batches of `steps`: each step's clips from `loader`, cut into micro-batches of
    /// `micro` clips, each prepared by `objective` on `device` (the training device without
    /// autodiff); with `ahead`, on a thread of their own from now on.
    pub fn new(objective: O, loader: Prefetcher, micro: usize, steps: Range<u64>, device: Device, ahead: bool) -> Self {
        if !ahead {
            return BatchStream { source: Source::OnDemand { objective, loader, micro, device } };
        }
        let (tx, rx) = sync_channel(1);
        let thread = std::thread::Builder::new()
            .name("batches".into())
            .spawn(move || {
                sampo_ops::device::use_side_stream(&device);
                for _ in steps {
                    let batches = prepare(&objective, &loader, micro, &device);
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
    pub fn next(&mut self) -> anyhow::Result<(Vec<O::Batch>, f64)> {
        let wait = Instant::now();
        let batches = match &mut self.source {
            Source::OnDemand { objective, loader, micro, device } => prepare(objective, loader, *micro, device),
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

/// One step's micro-batches, finished on the device.
fn prepare<O: Objective>(objective: &O, loader: &Prefetcher, micro: usize, device: &Device) -> anyhow::Result<Vec<O::Batch>> {
    let clips = loader.next()?;
    let batches = clips.chunks(micro).map(|c| objective.prepare(c)).collect();
    sampo_ops::device::sync_queued(device);
    Ok(batches)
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
