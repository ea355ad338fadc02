//! Few-row inference products at the planner's shapes: f32 panels (`packed::matmul_bias`)
//! against bf16 products (`amx::matmul_rows`: AMX tiles or AVX512-BF16, whichever
//! `amx::engine` finds), one thread.
use salt_shared::nn::amx::{matmul_rows, set_matmul_precision, MatmulPrecision, PackedB};
use salt_shared::nn::packed::{matmul_bias, pack_transposed};
use std::time::Instant;
fn main() {
    set_matmul_precision(MatmulPrecision::Bf16).expect("bf16 products");
    set_matmul_precision(MatmulPrecision::F32).unwrap();
    for &(rows, k, n) in &[
        (50usize, 32usize, 256usize),
        (50, 256, 256),
        (50, 256, 512),
        (50, 290, 256),
        (50, 256, 32),
        (50, 256, 1),
        (500, 256, 256),
        (500, 290, 256),
        (500, 256, 512),
    ] {
        let w: Vec<f32> = (0..n * k).map(|i| ((i as f32) * 0.37).sin() * 0.1).collect();
        let x: Vec<f32> = (0..rows * k).map(|i| ((i as f32) * 0.11).cos()).collect();
        let bias = vec![0.1f32; n];
        let mut pk = vec![0.0f32; n * k];
        pack_transposed(&w, n, k, &mut pk);
        let mut pb = PackedB::default();
        pb.pack(k, n, &w, true);
        let mut y1 = vec![0.0f32; rows * n];
        let mut y2 = vec![0.0f32; rows * n];
        let reps = (1e9 / (2.0 * (rows * n * k) as f64)).max(3.0) as usize;
        let t = Instant::now();
        for _ in 0..reps {
            matmul_bias(rows, k, n, &x, k, &pk, &bias, false, &mut y1, n);
        }
        let f = t.elapsed().as_secs_f64() / reps as f64;
        let t = Instant::now();
        for _ in 0..reps {
            matmul_rows(rows, &x, k, &pb, Some(&bias), &mut y2, n);
        }
        let b = t.elapsed().as_secs_f64() / reps as f64;
        let err = y1.iter().zip(&y2).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        println!("rows {rows:4} k {k:4} n {n:4}: f32 {:8.2} us  bf16 {:8.2} us  ratio {:.2}  max err {err:.2e}", f * 1e6, b * 1e6, b / f);
    }
}
