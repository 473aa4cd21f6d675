//! The steps' micro-batches, prepared ahead of the step that trains on them.
//!
//! Preparing a transformer batch means tokenizing its clips, a few hundred small kernels on
//! the GPU. Queued on the training thread's stream they would run after the step before, and
//! their host time would add to the step's; here a thread of their own queues them on a
//! stream of its own, so they run beside the step. A batch is finished on the device before
//! it is handed over, so the training stream never reads a half-written one; it is dropped
//! after its step, whose read-back of the gradient norm comes after everything that reads it,
//! so its memory is never reused while the training stream still needs it.

use std::ops::Range;
use std::sync::mpsc::{sync_channel, Receiver};
use std::thread::JoinHandle;
use std::time::Instant;

use burn::tensor::Device;
use sampo_data::loader::Prefetcher;

use crate::stage::Objective;

/// Micro-batches for a range of steps, in order, from a thread that runs up to two steps ahead.
pub struct BatchStream<B> {
    rx: Option<Receiver<anyhow::Result<Vec<B>>>>,
    thread: Option<JoinHandle<()>>,
}

impl<B: Send + 'static> BatchStream<B> {
    /// Starts preparing the batches of `steps`: each step's clips from `loader`, cut into
    /// micro-batches of `micro` clips, each prepared by `objective` on `device` (the training
    /// device without autodiff).
    pub fn spawn<O>(objective: O, loader: Prefetcher, micro: usize, steps: Range<u64>, device: Device) -> Self
    where
        O: Objective<Batch = B> + Send + 'static,
    {
        let (tx, rx) = sync_channel(1);
        let thread = std::thread::Builder::new()
            .name("batches".into())
            .spawn(move || {
                sampo_ops::device::use_side_stream(&device);
                for _ in steps {
                    let batches = loader.next().map_err(anyhow::Error::from).map(|clips| {
                        let batches: Vec<B> = clips.chunks(micro).map(|c| objective.prepare(c)).collect();
                        sampo_ops::device::sync_queued(&device);
                        batches
                    });
                    let failed = batches.is_err();
                    if tx.send(batches).is_err() || failed {
                        return;
                    }
                }
            })
            .expect("starting the batch thread");
        BatchStream { rx: Some(rx), thread: Some(thread) }
    }

    /// The next step's micro-batches, and the seconds this waited for them (the loader's or
    /// the preparation's share of the step, when either falls behind).
    pub fn next(&mut self) -> anyhow::Result<(Vec<B>, f64)> {
        let wait = Instant::now();
        let received = self.rx.as_ref().expect("an open stream").recv();
        match received {
            Ok(batches) => Ok((batches?, wait.elapsed().as_secs_f64())),
            // The thread ended without sending: it panicked (or the steps ran out); its
            // panic is this thread's.
            Err(_) => match self.thread.take().map(JoinHandle::join) {
                Some(Err(panic)) => std::panic::resume_unwind(panic),
                _ => anyhow::bail!("no batch left to prepare"),
            },
        }
    }
}

impl<B> Drop for BatchStream<B> {
    fn drop(&mut self) {
        // A thread blocked on sending sees the channel closed and stops; one preparing finishes
        // that batch first. Joining it keeps its kernels from outliving the run.
        drop(self.rx.take());
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}
