//! Micro-benchmark of the fused forward and forward+VJP passes alone (no attack loop):
//! `cargo run --release --example kernel_bench`.
use rlattack::engine::FusedMlp;
use rlattack::engine::{
    init,
    model::{DifferentiablePolicy, DistBatch},
};
use std::time::Instant;
fn main() {
    let spec = init::InitSpec::mlp(60, &[64, 64], 2);
    let m = init::init_policy(&spec);
    let f = FusedMlp::new(m).unwrap();
    for rows in [1usize, 64, 1024] {
        let obs = vec![0.3f32; rows * 60];
        let mut g = vec![0.0f32; rows * 60];
        let reps = 200_000 / rows;
        let t = Instant::now();
        for _ in 0..reps {
            f.forward(&obs, rows).unwrap();
        }
        let fwd = t.elapsed().as_secs_f64() / (reps * rows) as f64;
        let t = Instant::now();
        for _ in 0..reps {
            let mut up = |d: &DistBatch, g: &mut DistBatch| {
                g.primary.copy_from_slice(&d.primary);
            };
            f.forward_vjp(&obs, rows, &mut up, &mut g).unwrap();
        }
        let both = t.elapsed().as_secs_f64() / (reps * rows) as f64;
        println!("rows {rows}: forward {:.3} us/row, fwd+vjp {:.3} us/row", fwd * 1e6, both * 1e6);
    }
}
