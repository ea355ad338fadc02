//! GFLOP/s of `ops::sgemm` at the model's shapes on one thread; `-- bf16` runs them in bf16
//! (AMX tiles or AVX512-BF16, whichever `nn::amx::engine` finds).
use salt_shared::nn::amx::{set_matmul_precision, MatmulPrecision};
use salt_shared::nn::ops::sgemm;
use std::time::Instant;
fn main() {
    if std::env::args().any(|a| a == "bf16") {
        set_matmul_precision(MatmulPrecision::Bf16).expect("bf16 products");
    }
    for &(m, n, k, at, bt, label) in &[
        (50usize, 768usize, 256usize, false, true, "recurrent fwd B=50"),
        (50, 768, 256, false, false, "recurrent fwd B=50 pre-transposed"),
        (200, 768, 256, false, false, "recurrent fwd B=200 pre-transposed"),
        (100, 768, 256, false, false, "recurrent fwd B=100 pre-transposed"),
        (100, 768, 256, false, true, "recurrent fwd B=100"),
        (200, 768, 256, false, true, "recurrent fwd B=200 (skill)"),
        (50, 256, 768, false, false, "recurrent bwd dh B=50"),
        (2050, 768, 264, false, true, "input proj T*B=2050"),
        (768, 256, 2000, true, false, "dW_hh 3h x h, K=2000"),
        (768, 512, 2000, true, false, "dW_ih 3h x 2h, K=2000"),
        (2000, 512, 768, false, false, "dX 2000x512 from 768"),
        (2000, 256, 768, false, false, "dX 2000x256 from 768"),
        (768, 256, 2000, true, false, "dW_ih 3h x h, K=2000"),
    ] {
        let a = vec![0.5f32; m * k];
        let b = vec![0.25f32; k * n];
        let mut c = vec![0.0f32; m * n];
        let reps = (2e9 / (2.0 * (m * n * k) as f64)).max(3.0) as usize;
        sgemm(m, n, k, 1.0, &a, at, &b, bt, 0.0, &mut c);
        let t = Instant::now();
        for _ in 0..reps {
            sgemm(m, n, k, 1.0, &a, at, &b, bt, 1.0, &mut c);
        }
        let s = t.elapsed().as_secs_f64() / reps as f64;
        println!("{label:32} {:7.1} GFLOP/s ({:.3} ms)", 2.0 * (m * n * k) as f64 / s / 1e9, s * 1e3);
    }
}
