use salt_sim::controller::{ant::AntGait, tune};
fn main() {
    let g = AntGait::shipped().unwrap();
    let t = std::time::Instant::now();
    let (best, s) = tune::tune(&g, 16, 48, 150, 11, |it, s, g| eprintln!("it {it} best {s:.4} {:?} {:.1}s", g, t.elapsed().as_secs_f64())).unwrap();
    println!("{}", toml::to_string(&best).unwrap());
    eprintln!("score {s}");
}
