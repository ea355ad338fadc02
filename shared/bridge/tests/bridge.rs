//! Two "hosts" on one machine: two iceoryx2 domains that share no service, joined only by two
//! bridges over Zenoh on 127.0.0.1. A stand-in learner and planner live in the main domain, a
//! stand-in sim worker in the remote one; they use the run's real services and message types.

use salt_bridge::bridge::run;
use salt_bridge::BridgeCounters;
use salt_bridge::BridgeSection;
use salt_bridge::{BridgeOptions, Dims, Side};
use salt_shared::ipc::services::{response_event_name, ACK_BUFFER};
use salt_shared::ipc::{ChunkAck, ChunkHeader, RunServices, SkillRequestHeader, SkillResponseHeader, WeightsHeader};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const DIMS: Dims = Dims { chunk_floats: 6, num_params: 5, request_floats: 3, skill_floats: 2, obs_dim: 1, act_dim: 1 };

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A `[bridge]` section listening on `port`, with a credentials file of its own.
fn section(dir: &Path, port: u16, secret: &str) -> BridgeSection {
    use std::os::unix::fs::PermissionsExt;
    let credentials = dir.join(format!("{secret}.credentials"));
    std::fs::write(&credentials, format!("salt:{secret}\n")).unwrap();
    std::fs::set_permissions(&credentials, std::fs::Permissions::from_mode(0o600)).unwrap();
    BridgeSection { listen: format!("tcp/127.0.0.1:{port}"), credentials, skill_timeout_s: 2.0, weights_every_s: 0.0 }
}

fn start_bridge(run_name: &str, side: Side, domain: &str, section: &BridgeSection, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<BridgeCounters> {
    let zenoh = section.zenoh_config(side, Some(&section.listen)).unwrap();
    let opts = BridgeOptions {
        run: run_name.into(),
        side,
        dims: DIMS,
        zenoh,
        domain: Some(domain.into()),
        skill_timeout: Duration::from_secs(2),
        binary: [0; 32],
        weights_every: Duration::ZERO,
    };
    std::thread::spawn(move || run(&opts, &stop, |_| {}).unwrap())
}

#[test]
fn a_remote_workers_chunks_skills_acks_and_weights_cross_two_bridges() {
    let run_name = format!("bridge{}", std::process::id());
    let (main_domain, remote_domain) = (format!("m{}", std::process::id()), format!("r{}", std::process::id()));
    let stop = Arc::new(AtomicBool::new(false));
    let dir = tempfile::tempdir().unwrap();
    let bridge = section(dir.path(), free_port(), "s3cret");
    let main_bridge = start_bridge(&run_name, Side::Main, &main_domain, &bridge, stop.clone());

    // The main host: a learner that acknowledges every chunk and publishes weights, and a
    // planner that answers each request with (state[0] + 1, 7).
    let stored = Arc::new(Mutex::new(Vec::<(u64, Vec<f32>)>::new()));
    let main_host = {
        let (run_name, stop, stored) = (run_name.clone(), stop.clone(), stored.clone());
        std::thread::spawn(move || {
            let svc = RunServices::open_in(&run_name, "learner", Some(&main_domain)).unwrap();
            let chunks = svc.chunks().unwrap().subscriber_builder().create().unwrap();
            let acks = svc.acks().unwrap().publisher_builder().create().unwrap();
            let weights = svc.weights().unwrap().publisher_builder().initial_max_slice_len(DIMS.num_params).create().unwrap();
            let server = svc.skill().unwrap().server_builder().initial_max_slice_len(DIMS.skill_floats).create().unwrap();
            let mut version = 0u64;
            let mut last_weights = Instant::now() - Duration::from_secs(1);
            while !stop.load(Ordering::Relaxed) {
                while let Some(s) = chunks.receive().unwrap() {
                    let h = *s.user_header();
                    stored.lock().unwrap().push((h.seq, s.payload().to_vec()));
                    acks.send_copy(ChunkAck { worker: h.worker, incarnation: h.incarnation, seq: h.seq }).unwrap();
                }
                while let Some(req) = server.receive().unwrap() {
                    let z = [req.payload()[0] + 1.0, 7.0];
                    let mut resp = req.loan_slice_uninit(2).unwrap();
                    *resp.user_header_mut() =
                        SkillResponseHeader { env_slot: req.user_header().env_slot, weights_version: version, ..Default::default() };
                    resp.write_from_slice(&z).send().unwrap();
                }
                if last_weights.elapsed() > Duration::from_millis(200) {
                    version += 1;
                    let mut w = weights.loan_slice_uninit(DIMS.num_params).unwrap();
                    *w.user_header_mut() = WeightsHeader { version, num_params: DIMS.num_params as u64, ..Default::default() };
                    w.write_from_slice(&[version as f32; 5]).send().unwrap();
                    last_weights = Instant::now();
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    // Joins after the main host has published weights: it must be given the current ones.
    std::thread::sleep(Duration::from_millis(500));
    let remote_bridge = start_bridge(&run_name, Side::Remote, &remote_domain, &bridge, stop.clone());

    // The remote host: a worker with nothing but the bridge on its side.
    let svc = RunServices::open_in(&run_name, "worker-7", Some(&remote_domain)).unwrap();
    let chunk_pub = svc.chunks().unwrap().publisher_builder().initial_max_slice_len(DIMS.chunk_floats).create().unwrap();
    let acks = svc.acks().unwrap().subscriber_builder().create().unwrap();
    let weights = svc.weights().unwrap().subscriber_builder().create().unwrap();
    let client = svc.skill().unwrap().client_builder().initial_max_slice_len(DIMS.request_floats).create().unwrap();
    let responses = svc.event(&response_event_name(7)).unwrap();
    let woken = responses.listener_builder().create().unwrap();

    // A skill, through both bridges and the main host's planner.
    let mut skill = None;
    let t0 = Instant::now();
    while skill.is_none() && t0.elapsed() < Duration::from_secs(20) {
        let mut req = client.loan_slice_uninit(3).unwrap();
        *req.user_header_mut() = SkillRequestHeader { worker: 7, env_slot: 1, seed: 9 };
        let pending = req.write_from_slice(&[41.0, 0.5, 0.5]).send().unwrap();
        let asked = Instant::now();
        while asked.elapsed() < Duration::from_secs(3) {
            if let Some(r) = pending.receive().unwrap() {
                skill = Some((r.user_header().env_slot, r.payload().to_vec()));
                break;
            }
            let _ = woken.timed_wait(|_| {}, Duration::from_millis(50));
        }
    }
    assert_eq!(skill, Some((1, vec![42.0, 7.0])), "the planner's answer came back to the asking worker");

    // Chunks go out, every one is stored once and acknowledged back.
    let n = 200u64;
    let mut acked = std::collections::BTreeSet::new();
    let mut sent = 0u64;
    let t0 = Instant::now();
    while acked.len() < n as usize && t0.elapsed() < Duration::from_secs(30) {
        // At most ACK_BUFFER in flight, as a worker's outbox keeps it; resend what is not acknowledged after a second.
        if sent < n && (sent as usize) - acked.len() < ACK_BUFFER {
            let mut s = chunk_pub.loan_slice_uninit(DIMS.chunk_floats).unwrap();
            *s.user_header_mut() = ChunkHeader { worker: 7, incarnation: 1, seq: sent, len: 1, ..Default::default() };
            s.write_from_slice(&[sent as f32; 6]).send().unwrap();
            sent += 1;
        }
        while let Some(a) = acks.receive().unwrap() {
            if a.payload().worker == 7 {
                acked.insert(a.payload().seq);
            }
        }
        if sent == n {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    assert_eq!(acked.len(), n as usize, "acknowledged {} of {n}", acked.len());
    let stored_seqs: std::collections::BTreeSet<u64> = stored.lock().unwrap().iter().map(|(s, _)| *s).collect();
    assert_eq!(stored_seqs.len(), n as usize);
    assert!(stored.lock().unwrap().iter().all(|(s, d)| d == &vec![*s as f32; 6]), "payloads arrive intact");

    // Weights: the current version on joining, then newer ones as they are published.
    let mut versions = vec![];
    let t0 = Instant::now();
    while versions.len() < 3 && t0.elapsed() < Duration::from_secs(10) {
        if let Some(w) = weights.receive().unwrap() {
            assert_eq!(w.payload(), &[w.user_header().version as f32; 5]);
            versions.push(w.user_header().version);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(versions.len() >= 3 && versions.windows(2).all(|v| v[1] > v[0]), "weights versions {versions:?}");
    assert!(versions[0] > 1, "a late joiner starts from the current weights, not the first: {versions:?}");

    stop.store(true, Ordering::Relaxed);
    let (m, r) = (main_bridge.join().unwrap(), remote_bridge.join().unwrap());
    main_host.join().unwrap();
    assert!(m.chunks >= n && r.chunks >= n && m.acks >= n && r.acks >= n, "{m:?} {r:?}");
    assert_eq!((m.dropped_foreign_run, m.dropped_malformed, r.dropped_foreign_run, r.dropped_malformed), (0, 0, 0, 0), "{m:?} {r:?}");
}

#[test]
fn a_peer_without_the_credentials_is_refused() {
    salt_bridge::refusals::log_refusals();
    let run_name = format!("auth{}", std::process::id());
    let stop = Arc::new(AtomicBool::new(false));
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let main_side = section(dir.path(), port, "right");
    let main_bridge = start_bridge(&run_name, Side::Main, &format!("am{}", std::process::id()), &main_side, stop.clone());
    let intruder = section(dir.path(), port, "wrong");
    let remote_domain = format!("ar{}", std::process::id());
    let remote_bridge = start_bridge(&run_name, Side::Remote, &remote_domain, &intruder, stop.clone());
    // The intruder's worker publishes chunks for 2 s: none may reach the main host.
    let svc = RunServices::open_in(&run_name, "worker-1", Some(&remote_domain)).unwrap();
    let chunk_pub = svc.chunks().unwrap().publisher_builder().initial_max_slice_len(DIMS.chunk_floats).create().unwrap();
    let t0 = Instant::now();
    let mut seq = 0;
    while t0.elapsed() < Duration::from_secs(2) {
        let mut s = chunk_pub.loan_slice_uninit(DIMS.chunk_floats).unwrap();
        *s.user_header_mut() = ChunkHeader { worker: 1, seq, len: 1, ..Default::default() };
        s.write_from_slice(&[0.0; 6]).send().unwrap();
        seq += 1;
        std::thread::sleep(Duration::from_millis(10));
    }
    stop.store(true, Ordering::Relaxed);
    let (m, r) = (main_bridge.join().unwrap(), remote_bridge.join().unwrap());
    assert!(r.chunks > 0, "the intruder's bridge took its worker's chunks: {r:?}");
    assert_eq!(m.chunks, 0, "chunks crossed without the credentials: {m:?}");
    assert!(m.refused_peers > 0, "the main host's bridge counted (and logged) the refusal: {m:?}");
}
