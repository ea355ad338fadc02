use salt_sim::{controller, EnvConfig, EnvModel};
fn main() {
    let name = std::env::args().nth(1).unwrap_or("antmaze-medium".into());
    let n: usize = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(20);
    let m = EnvModel::new(EnvConfig::preset(&name).unwrap()).unwrap();
    let t = std::time::Instant::now();
    let r = controller::evaluate_scripted(&m, n, 1000).unwrap();
    let s = r.iter().filter(|x| x.success).count();
    for x in &r { eprintln!("{:?}", x); }
    println!("{name}: {s}/{n} in {:.1}s", t.elapsed().as_secs_f64());
}
