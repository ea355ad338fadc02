//! The few-row packed kernel (`nn::packed`) at the shapes that use it, one thread: planner layers
//! (50 rows per thread) hot and cycling through 2 MB of weights as a rollout step does, and the
//! GRU's recurrent products (forward 256 -> 768, backward 768 -> 256). Best of 5 rounds.
//! `cargo run --release -p salt-shared --example packed_kernel`
use salt_shared::nn::packed::{matmul_bias, pack};
use std::time::Instant;

fn main() {
    for &(rows, k, n, mats, label) in &[
        (50usize, 288usize, 256usize, 1usize, "planner first layer"),
        (50, 288, 256, 8, "planner first layer, 8 weight sets"),
        (50, 256, 512, 4, "prior heads, 4 weight sets"),
        (50, 256, 768, 1, "GRU recurrent forward"),
        (50, 768, 256, 1, "GRU recurrent backward (dh)"),
    ] {
        let x: Vec<f32> = (0..rows * k).map(|i| (i % 17) as f32 * 0.01).collect();
        let weights: Vec<Vec<f32>> = (0..mats)
            .map(|m| {
                let b: Vec<f32> = (0..k * n).map(|i| ((i + m) % 13) as f32 * 0.01).collect();
                let mut p = vec![0.0; k * n];
                pack(&b, k, n, &mut p);
                p
            })
            .collect();
        let bias = vec![0.1f32; n];
        let mut y = vec![0.0f32; rows * n];
        let reps = (4e9 / (2.0 * (rows * n * k) as f64)) as usize;
        let mut best = f64::MAX;
        for _ in 0..5 {
            let t = Instant::now();
            for r in 0..reps {
                matmul_bias(rows, k, n, &x, k, &weights[r % mats], &bias, true, &mut y, n);
            }
            best = best.min(t.elapsed().as_secs_f64() / reps as f64);
        }
        println!("{label:38} {rows} x {k} x {n}: {:6.1} GFLOP/s", 2.0 * (rows * n * k) as f64 / best / 1e9);
    }
}
