//! Reads real converter output: the Meta-World episodes in `../shared/data/metaworld-mini`.
//! Expected sums were computed offline with numpy (`np.load(f)['image'].astype(np.int64).sum()`).

use std::path::PathBuf;

use sampo_data::read_episode;

fn shared_episode() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/metaworld-mini/metaworld_push_v3/train_eps_00000001.npz")
}

#[test]
fn metaworld_episode_matches_numpy() {
    let ep = read_episode(&shared_episode()).expect("../shared/data/metaworld-mini is beside the checkout");
    assert_eq!((ep.len, ep.height, ep.width, ep.action_dim), (32, 64, 64, 4));
    assert_eq!(ep.frames.iter().map(|&b| b as u64).sum::<u64>(), 42_375_275);
    assert_eq!(ep.frame(5)[(10 * 64 + 20) * 3 + 1], 31);
    let action_sum: f64 = ep.actions.iter().map(|&a| a as f64).sum();
    assert!((action_sum - 10.33594573661685).abs() < 1e-4, "{action_sum}");
    let reward_sum: f64 = ep.rewards.unwrap().iter().map(|&r| r as f64).sum();
    assert!((reward_sum - 849.7462532967329).abs() < 1e-3, "{reward_sum}");
}

#[test]
fn truncated_episode_is_rejected_with_its_path() {
    let bytes = std::fs::read(shared_episode()).unwrap();
    let cut = &bytes[..bytes.len() / 2];
    let err = sampo_data::Episode::from_npz(cut, "cut.npz".as_ref()).unwrap_err().to_string();
    assert!(err.starts_with("cut.npz: not a readable .npz episode"), "{err}");
}
