//! Synthetic robot-pushing episodes: an arm-like link ending in a round gripper pushes
//! coloured blocks across a textured table. The recorded action is the gripper velocity that
//! moved it (plus a gripper flag and zero padding to the dataset's action width), so a world
//! model can only predict the motion by reading the actions. Deterministic from a seed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Episode;

/// Shape of generated episodes.
#[derive(Debug, Clone, Copy)]
pub struct SynthSpec {
    /// Frames per episode.
    pub frames: usize,
    /// Side length in pixels.
    pub size: usize,
    /// Action width (≥ 2: velocity x, y; then a gripper flag; then zeros).
    pub action_dim: usize,
    /// Blocks on the table.
    pub blocks: usize,
}

const MAX_SPEED: f32 = 3.0; // pixels per frame at |action| = 1, for a 64 px frame
const GRIPPER_RADIUS: f32 = 4.5;
const BLOCK_HALF: f32 = 5.0;

struct Block {
    x: f32,
    y: f32,
    colour: [u8; 3],
}

/// One episode from `seed`.
pub fn synth_episode(seed: u64, spec: &SynthSpec) -> Episode {
    assert!(spec.action_dim >= 2, "synthetic actions need at least 2 dims");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = spec.size as f32 / 64.0; // geometry is designed at 64 px and scaled
    let margin = 10.0 * s;
    let size = spec.size as f32;
    let pos = |rng: &mut ChaCha8Rng| (rng.random_range(margin..size - margin), rng.random_range(margin..size - margin));
    let table = background(&mut rng, spec.size);
    let mut blocks: Vec<Block> = (0..spec.blocks)
        .map(|_| {
            let (x, y) = pos(&mut rng);
            let colour = [rng.random_range(120..255), rng.random_range(20..200), rng.random_range(20..160)];
            Block { x, y, colour }
        })
        .collect();
    let (mut gx, mut gy) = pos(&mut rng);
    let mut target = rng.random_range(0..spec.blocks.max(1));
    let mut push_dir = rng.random_range(0.0..std::f32::consts::TAU);

    let n_px = spec.size * spec.size * 3;
    let mut frames = Vec::with_capacity(spec.frames * n_px);
    let mut actions = Vec::with_capacity(spec.frames * spec.action_dim);
    for t in 0..spec.frames {
        frames.extend(render(&table, &blocks, gx, gy, spec.size, s));
        // Scripted expert: go behind the target block, then push it along push_dir.
        let (ax, ay, contact) = match blocks.get(target) {
            Some(b) => {
                let (bx, by) = (b.x - push_dir.cos() * 9.0 * s, b.y - push_dir.sin() * 9.0 * s);
                let (dx, dy) = (bx - gx, by - gy);
                let dist = (dx * dx + dy * dy).sqrt();
                if dist > 2.0 * s {
                    (dx / dist.max(MAX_SPEED * s), dy / dist.max(MAX_SPEED * s), 0.0)
                } else {
                    (push_dir.cos() * 0.8, push_dir.sin() * 0.8, 1.0)
                }
            }
            None => (0.0, 0.0, 0.0),
        };
        let noise = 0.15;
        let ax = (ax + rng.random_range(-noise..noise)).clamp(-1.0, 1.0);
        let ay = (ay + rng.random_range(-noise..noise)).clamp(-1.0, 1.0);
        let mut a = vec![0.0f32; spec.action_dim];
        a[0] = ax;
        a[1] = ay;
        if spec.action_dim > 2 {
            a[2] = contact;
        }
        actions.extend(a);
        // The action applied after frame t moves the gripper; blocks in contact are pushed out.
        gx = (gx + ax * MAX_SPEED * s).clamp(0.0, size - 1.0);
        gy = (gy + ay * MAX_SPEED * s).clamp(0.0, size - 1.0);
        for b in blocks.iter_mut() {
            push_out(b, gx, gy, s, size);
        }
        if t % 12 == 11 {
            target = rng.random_range(0..spec.blocks.max(1));
            push_dir = rng.random_range(0.0..std::f32::consts::TAU);
        }
    }
    Episode { frames, len: spec.frames, height: spec.size, width: spec.size, actions, action_dim: spec.action_dim, rewards: None, tracks: None }
}

/// Moves a block out of the gripper disc along the shortest axis (an axis-aligned push).
fn push_out(b: &mut Block, gx: f32, gy: f32, s: f32, size: f32) {
    let reach = (BLOCK_HALF + GRIPPER_RADIUS) * s;
    let (dx, dy) = (b.x - gx, b.y - gy);
    if dx.abs() < reach && dy.abs() < reach {
        if dx.abs() > dy.abs() {
            b.x = gx + reach * dx.signum();
        } else {
            b.y = gy + reach * dy.signum();
        }
        let lim = BLOCK_HALF * s;
        b.x = b.x.clamp(lim, size - lim);
        b.y = b.y.clamp(lim, size - lim);
    }
}

/// A table colour with a gentle gradient and a few static blotches.
fn background(rng: &mut ChaCha8Rng, size: usize) -> Vec<u8> {
    let base = [rng.random_range(60..140) as f32, rng.random_range(60..140) as f32, rng.random_range(60..140) as f32];
    let spots: Vec<(f32, f32, f32, f32)> = (0..6)
        .map(|_| {
            let r = rng.random_range(3.0..9.0) * size as f32 / 64.0;
            (rng.random_range(0.0..size as f32), rng.random_range(0.0..size as f32), r, rng.random_range(-25.0..25.0))
        })
        .collect();
    let mut img = vec![0u8; size * size * 3];
    for y in 0..size {
        for x in 0..size {
            let grad = 20.0 * (y as f32 / size as f32 - 0.5);
            let spot: f32 = spots.iter().filter(|(sx, sy, r, _)| (x as f32 - sx).powi(2) + (y as f32 - sy).powi(2) < r * r).map(|s| s.3).sum();
            for c in 0..3 {
                img[(y * size + x) * 3 + c] = (base[c] + grad + spot).clamp(0.0, 255.0) as u8;
            }
        }
    }
    img
}

fn render(table: &[u8], blocks: &[Block], gx: f32, gy: f32, size: usize, s: f32) -> Vec<u8> {
    let mut img = table.to_vec();
    let mut paint = |x: usize, y: usize, c: [u8; 3]| img[(y * size + x) * 3..(y * size + x) * 3 + 3].copy_from_slice(&c);
    let base_x = size as f32 / 2.0;
    for y in 0..size {
        for x in 0..size {
            let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
            for b in blocks {
                if (px - b.x).abs() < BLOCK_HALF * s && (py - b.y).abs() < BLOCK_HALF * s {
                    paint(x, y, b.colour);
                }
            }
            // The arm: a link from the base above the frame to the gripper.
            if distance_to_segment(px, py, base_x, -4.0, gx, gy) < 1.6 * s {
                paint(x, y, [200, 200, 210]);
            }
            if (px - gx).powi(2) + (py - gy).powi(2) < (GRIPPER_RADIUS * s).powi(2) {
                paint(x, y, [30, 30, 40]);
            }
        }
    }
    img
}

fn distance_to_segment(px: f32, py: f32, ax: f32, ay: f32, bx: f32, by: f32) -> f32 {
    let (vx, vy) = (bx - ax, by - ay);
    let t = (((px - ax) * vx + (py - ay) * vy) / (vx * vx + vy * vy).max(1e-6)).clamp(0.0, 1.0);
    ((px - ax - t * vx).powi(2) + (py - ay - t * vy).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> SynthSpec {
        SynthSpec { frames: 24, size: 64, action_dim: 3, blocks: 2 }
    }

    #[test]
    fn deterministic_from_seed() {
        assert_eq!(synth_episode(5, &spec()), synth_episode(5, &spec()));
        assert_ne!(synth_episode(5, &spec()).frames, synth_episode(6, &spec()).frames);
    }

    #[test]
    fn the_gripper_moves_as_the_actions_say() {
        // Track the dark gripper's centroid: its displacement follows action · MAX_SPEED.
        let ep = synth_episode(11, &spec());
        let centroid = |t: usize| {
            let f = ep.frame(t);
            let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
            for y in 0..64 {
                for x in 0..64 {
                    let p = &f[(y * 64 + x) * 3..(y * 64 + x) * 3 + 3];
                    if p == [30, 30, 40] {
                        sx += x as f32 + 0.5;
                        sy += y as f32 + 0.5;
                        n += 1.0;
                    }
                }
            }
            (sx / n, sy / n, n)
        };
        let mut checked = 0;
        for t in 0..ep.len - 1 {
            let (x0, y0, n0) = centroid(t);
            let (x1, y1, n1) = centroid(t + 1);
            // Only where the whole disc is visible in both frames (not at the border).
            if n0 < 55.0 || n1 < 55.0 || (n0 - n1).abs() > 4.0 {
                continue;
            }
            let a = &ep.actions[t * 3..t * 3 + 2];
            assert!((x1 - x0 - a[0] * MAX_SPEED).abs() < 0.8, "t {t}: dx {} vs action {}", x1 - x0, a[0]);
            assert!((y1 - y0 - a[1] * MAX_SPEED).abs() < 0.8, "t {t}: dy {} vs action {}", y1 - y0, a[1]);
            checked += 1;
        }
        assert!(checked >= 10, "too few visible steps ({checked})");
    }

    #[test]
    fn round_trips_through_npz() {
        let ep = synth_episode(3, &spec());
        let bytes = ep.to_npz().unwrap();
        assert_eq!(Episode::from_npz(&bytes, "x.npz".as_ref()).unwrap(), ep);
    }
}
