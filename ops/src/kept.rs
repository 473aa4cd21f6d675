//! Device tensors made once from host values and kept, by a key that names the device: a
//! forward that needs the same small table at every call (a mask, an embedding, a resize
//! matrix) then uploads nothing after the first, so the host stages no copy while the GPU
//! waits, and a CUDA graph of the step has no upload to refuse.

use burn::prelude::*;

/// A device, and whether tensors on it are autodiff's: burn's `Device` equality does not tell
/// a device and its autodiff version apart, and a tensor kept for one is wrong for the other.
#[derive(Debug, Clone, PartialEq)]
pub struct On(Device, bool);

impl On {
    /// `device` as a key.
    pub fn of(device: &Device) -> Self {
        On(device.clone(), device.is_autodiff())
    }
}

/// Values by key, looked up in order (each holder keeps a handful).
pub type Shelf<K, V> = Vec<(K, V)>;

/// The value kept under `key`, made by `make` and kept if there is none yet.
pub fn kept<K: PartialEq, V: Clone>(shelf: &mut Shelf<K, V>, key: K, make: impl FnOnce() -> V) -> V {
    if let Some((_, value)) = shelf.iter().find(|(k, _)| *k == key) {
        return value.clone();
    }
    let value = make();
    shelf.push((key, value.clone()));
    value
}
