//! Dropout masks that a data-parallel shard can reproduce.
//!
//! Burn's [`Dropout`] draws its masks from the backend's one global generator, so two shards
//! computing their halves of a batch at the same time would take draws from it in whatever
//! order their threads run: the same seed would not give the same step twice. A shard therefore
//! runs its forward pass inside [`with_seed`], and every dropout in it draws from that thread's
//! own generator; outside [`with_seed`] (one shard, validation, inference) Burn's dropout runs
//! unchanged.

use std::cell::RefCell;

use burn::nn::Dropout;
use burn::tensor::{Tensor, TensorData};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

thread_local! {
    static SHARD_RNG: RefCell<Option<StdRng>> = const { RefCell::new(None) };
}

/// Runs `f` with this thread's dropout masks drawn from a generator seeded by `seed`, and
/// restores the previous state afterwards.
pub fn with_seed<R>(seed: u64, f: impl FnOnce() -> R) -> R {
    let previous = SHARD_RNG.with(|r| r.replace(Some(StdRng::seed_from_u64(seed))));
    let out = f();
    SHARD_RNG.with(|r| *r.borrow_mut() = previous);
    out
}

/// `dropout` applied to `x`: inside [`with_seed`] with masks from the thread's generator
/// (the same arithmetic as Burn's: keep with probability `1 - p`, scale by `1 / (1 - p)`,
/// active only on an autodiff device), otherwise Burn's own forward.
pub(crate) fn apply<const D: usize>(dropout: &Dropout, x: Tensor<D>) -> Tensor<D> {
    let p = dropout.prob;
    if p == 0.0 || !x.device().is_autodiff() {
        return dropout.forward(x);
    }
    let mask = SHARD_RNG.with(|r| {
        r.borrow_mut().as_mut().map(|rng| {
            let n = x.shape().num_elements();
            (0..n)
                .map(|_| {
                    if rng.random::<f64>() < 1.0 - p {
                        1.0f32
                    } else {
                        0.0
                    }
                })
                .collect::<Vec<f32>>()
        })
    });
    match mask {
        None => dropout.forward(x),
        Some(mask) => {
            let dims = x.dims();
            let device = x.device();
            let mask = Tensor::<D>::from_data(TensorData::new(mask, dims), &device);
            x * mask * (1.0 / (1.0 - p))
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::DropoutConfig;
    use burn::tensor::Device;

    use super::*;

    fn ones(device: &Device) -> Tensor<2> {
        Tensor::ones([64, 64], device)
    }

    #[test]
    fn the_same_seed_gives_the_same_mask_and_the_keep_rate_is_one_minus_p() {
        let device = Device::flex().autodiff();
        let dropout = DropoutConfig::new(0.25).init();
        let a = with_seed(7, || apply(&dropout, ones(&device)));
        let b = with_seed(7, || apply(&dropout, ones(&device)));
        let c = with_seed(8, || apply(&dropout, ones(&device)));
        let a: Vec<f32> = a.inner().into_data().try_to_vec::<f32>().unwrap();
        let b: Vec<f32> = b.inner().into_data().try_to_vec::<f32>().unwrap();
        let c: Vec<f32> = c.inner().into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        let kept = a.iter().filter(|&&v| v != 0.0).count() as f64 / a.len() as f64;
        assert!((kept - 0.75).abs() < 0.03, "kept {kept}");
        // Kept values are scaled so the expectation is unchanged.
        assert!(a.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.75).abs() < 1e-6));
    }

    #[test]
    fn without_an_autodiff_device_nothing_is_dropped() {
        let device = Device::flex();
        let dropout = DropoutConfig::new(0.5).init();
        let y = with_seed(1, || apply(&dropout, ones(&device)));
        let y: Vec<f32> = y.into_data().try_to_vec::<f32>().unwrap();
        assert!(y.iter().all(|&v| v == 1.0));
    }
}
