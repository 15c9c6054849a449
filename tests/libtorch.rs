//! The build found libtorch with no variable exported by hand (scripts/setup,
//! .cargo/config.toml and build.rs's rpath), and it computes on the CPU.
#![cfg(feature = "rl")] // PPO: the full build only

use tch::{Kind, Tensor};

#[test]
fn libtorch_links_and_computes_a_gradient() {
    let x = Tensor::from_slice(&[1.0f64, 2.0, 3.0]).set_requires_grad(true);
    let y = (&x * &x).sum(Kind::Double);
    y.backward();
    assert_eq!(y.double_value(&[]), 14.0);
    assert_eq!(Vec::<f64>::try_from(x.grad()).unwrap(), vec![2.0, 4.0, 6.0]);
}
