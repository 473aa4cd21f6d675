//! Reading clips: a slot's clip loaded (redrawn past an unreadable episode when skipping is
//! on), episodes and RLDS records read from the store, and frames cut into model layout.

use super::*;

impl MixtureIndex {
    /// Draws and reads the clip of a slot. With `skip_corrupt`, an unreadable episode is
    /// counted and the slot redrawn, deterministically, so every worker still agrees.
    pub fn load_slot(&self, split: Split, seed: u64, step: u64, slot: u64, seq_len: usize, image_size: usize, action_dim: usize) -> Result<Clip, DataError> {
        let mut n = 0;
        loop {
            let r = self.redraw(split, seed, step, slot, seq_len, n);
            match self.load_clip(split, &r, image_size, action_dim) {
                Err(e) if self.options.skip_corrupt && e.is_bad_episode() && n < MAX_REDRAWS => {
                    tracing::warn!("skipping unreadable episode: {e}");
                    self.skipped.fetch_add(1, Ordering::Relaxed);
                    n += 1;
                }
                result => return result,
            }
        }
    }

    /// Store key of an episode file, `<dataset>/<file>`.
    pub fn episode_key(&self, dataset: usize, split: Split, episode: usize) -> String {
        format!("{}/{}", self.datasets[dataset].name, self.episodes(dataset, split)[episode].file)
    }

    /// Reads a whole episode: its `.npz` file, or its record of an RLDS shard by one ranged
    /// read (checksums checked, every step's image decoded).
    pub fn load_episode(&self, dataset: usize, split: Split, episode: usize) -> Result<Episode, DataError> {
        self.load_episode_prefix(dataset, split, episode, usize::MAX)
    }

    /// [`Self::load_episode`] where only its first `max_len` frames are needed: the episode
    /// is decoded that far (an `.npz` image inflated, an RLDS record's JPEGs) and cut there.
    fn load_episode_prefix(&self, dataset: usize, split: Split, episode: usize, max_len: usize) -> Result<Episode, DataError> {
        match self.rlds_record(dataset, split, episode)? {
            Some(record) => record.layout.episode(&record.features, max_len).map_err(|m| record.bad(m)),
            None => {
                let key = self.episode_key(dataset, split, episode);
                Episode::from_npz_prefix(&self.store.get(&key)?, &episode_name(&self.store, &key), max_len)
            }
        }
    }

    /// An RLDS episode's record, by one ranged read, its checksums checked and its features
    /// parsed; `None` for an `.npz` episode.
    fn rlds_record(&self, dataset: usize, split: Split, episode: usize) -> Result<Option<Record<'_>>, DataError> {
        let (Some(layout), Some(span)) = (&self.layouts[dataset], self.episodes(dataset, split)[episode].record) else {
            return Ok(None);
        };
        let key = self.episode_key(dataset, split, episode);
        let bytes = self.store.get_range(&key, span.offset, span.len)?;
        let mut record = Record { layout, features: Features::new(), path: episode_name(&self.store, &key), number: span.number };
        let (data, _) = read_record(&bytes, span.offset).map_err(|e| record.bad(e.to_string()))?;
        record.features = parse_example(data).map_err(|e| record.bad(e.to_string()))?;
        Ok(Some(record))
    }

    /// Reads a clip: frames resized to `image_size`, actions padded to `action_dim`. An
    /// `.npz` image is inflated up to the clip's last frame (a deflate stream cannot skip);
    /// of an RLDS record only the clip's own frames are decoded.
    pub fn load_clip(&self, split: Split, r: &ClipRef, image_size: usize, action_dim: usize) -> Result<Clip, DataError> {
        let prompt = self.options.motion_prompt.as_ref().filter(|_| r.prompt);
        if let Some(record) = self.rlds_record(r.dataset, split, r.episode)? {
            let ep = record.layout.episode_of_steps(&record.features, &r.frames).map_err(|m| record.bad(m))?;
            let own_frames = ClipRef { frames: (0..r.frames.len()).collect(), ..r.clone() };
            return Ok(clip_from_episode(&ep, &own_frames, image_size, action_dim, prompt));
        }
        let last = r.frames.iter().max().map_or(0, |&t| t + 1);
        let ep = self.load_episode_prefix(r.dataset, split, r.episode, last)?;
        Ok(clip_from_episode(&ep, r, image_size, action_dim, prompt))
    }
}

/// An RLDS episode's parsed record and what names it in errors.
pub(super) struct Record<'a> {
    pub(super) layout: &'a RldsLayout,
    pub(super) features: Features,
    pub(super) path: PathBuf,
    pub(super) number: u64,
}

impl Record<'_> {
    pub(super) fn bad(&self, message: String) -> DataError {
        DataError::BadRecord { path: self.path.clone(), record: self.number, message }
    }
}

/// Cuts a clip's frames out of an episode into model layout, cropped and jittered by its
/// augmentation, with its motion prompt when `prompt` is given.
pub fn clip_from_episode(ep: &Episode, r: &ClipRef, image_size: usize, action_dim: usize, prompt: Option<&PromptSpec>) -> Clip {
    let (frames, augment) = (&r.frames, r.augment.as_ref());
    let n = image_size * image_size;
    let rect = augment.map_or(Rect::full(ep.height, ep.width), |a| a.crop_rect(ep.height, ep.width));
    let mut out = Vec::with_capacity(frames.len() * 3 * n);
    let mut actions = Vec::with_capacity(frames.len() * action_dim);
    for &t in frames {
        let mut rgb = resize_rgb(ep.frame(t), ep.width, rect, image_size);
        if let Some(a) = augment {
            a.jitter(&mut rgb);
        }
        // Interleaved RGB in [0, 255] to channel planes in [-1, 1].
        let start = out.len();
        out.resize(start + 3 * n, 0.0);
        let (red, rest) = out[start..].split_at_mut(n);
        let (green, blue) = rest.split_at_mut(n);
        for (i, p) in rgb.chunks_exact(3).enumerate() {
            (red[i], green[i], blue[i]) = (p[0] / 127.5 - 1.0, p[1] / 127.5 - 1.0, p[2] / 127.5 - 1.0);
        }
        let a = &ep.actions[t * ep.action_dim..(t + 1) * ep.action_dim];
        actions.extend((0..action_dim).map(|i| a.get(i).copied().unwrap_or(0.0)));
    }
    let prompt = prompt.and_then(|spec| motion_prompt(ep, frames, rect, &out[..spec.context_frames * 3 * n], image_size, spec));
    let rewards = ep.rewards.as_ref().map(|r| frames.iter().map(|&t| r[t]).collect());
    Clip { frames: out, actions, rewards, prompt, steps: r.steps.clone() }
}
