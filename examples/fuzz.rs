//! The long fuzz run: `cargo run --release --example fuzz -- N [SEED] [CONFIG_N]`.
//!
//! N inputs per parser (CONFIG_N for the configuration loader, default N: it is ~30 times
//! slower per input, a whole RunConfig each) (link frame parser + inbound filter, detection validator,
//! configuration loader), half random bytes of random length, half mutations of a valid
//! input (`boxtrack::fuzz::mutate`), each checked against the properties of
//! `boxtrack::fuzz`. Prints what each parser made of them and how fast; exits 1 on the
//! first broken property, printing the input (hex) to reproduce it.

use std::time::Instant;

use boxtrack::fuzz::{self, seeds, DICTIONARY};
use boxtrack::sim::rng::Rng;

fn random_bytes(rng: &mut Rng, max: u64) -> Vec<u8> {
    let n = (rng.next_u64() % max) as usize;
    (0..n).map(|_| rng.next_u64() as u8).collect()
}

fn fail(parser: &str, input: &[u8], why: String) -> ! {
    eprintln!("{parser}: property broken: {why}");
    eprintln!("input ({} bytes): {}", input.len(), input.iter().map(|b| format!("{b:02x}")).collect::<String>());
    std::process::exit(1);
}

fn report(parser: &str, n: u64, passed: u64, extra: &str, t0: Instant) {
    let s = t0.elapsed().as_secs_f64();
    println!(
        "{parser:<22} {n:>10} inputs  {passed:>10} passed  {:>10} rejected (counted)  {extra}  {s:>7.1} s  {:>9.0}/s",
        n - passed,
        n as f64 / s
    );
}

fn add(sum: &mut boxtrack::detection::DetectionCounters, c: &boxtrack::detection::DetectionCounters) {
    sum.frames_ok += c.frames_ok;
    for (s, x) in sum.frames_dropped.iter_mut().zip(c.frames_dropped) {
        *s += x;
    }
}

fn main() {
    let mut args = std::env::args().skip(1);
    let n: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(100_000);
    let seed: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(1);
    let config_n: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(n);
    println!("boxtrack fuzz: {n} inputs per parser ({config_n} for the config loader), seed {seed}");

    let t0 = Instant::now();
    let mut rng = Rng::new(seed, 1);
    let (base, mut frames, mut accepted, mut passed) = (seeds::frames(), 0u64, 0u64, 0u64);
    for i in 0..n {
        let input = if i % 2 == 0 {
            random_bytes(&mut rng, 1024)
        } else {
            let mut b = base.clone();
            fuzz::mutate(&mut rng, &mut b, &[]);
            b
        };
        let chunk = [1 + (rng.next_u64() % 300) as usize];
        match fuzz::check_frames(&input, &chunk, i % 4 == 0) {
            Ok(o) => {
                frames += o.frames;
                accepted += o.accepted;
                passed += u64::from(o.frames > 0);
            }
            Err(why) => fail("frame parser", &input, why),
        }
    }
    report("frame parser", n, passed, &format!("(frames {frames}, accepted {accepted})"), t0);

    let t0 = Instant::now();
    let mut rng = Rng::new(seed, 2);
    let mut v = fuzz::validator();
    let now_s = 1.8e9;
    let mut passed = 0u64;
    let mut c = boxtrack::detection::DetectionCounters::default();
    for i in 0..n {
        if i % 1000 == 0 {
            // A fresh validator now and then: a mutant far in the future must not leave
            // every later frame out of order.
            add(&mut c, &v.counters());
            v = fuzz::validator();
        }
        let input = if i % 2 == 0 {
            random_bytes(&mut rng, 512)
        } else {
            let mut b = seeds::detection(now_s - 100.0 + i as f64 * 1e-4);
            fuzz::mutate(&mut rng, &mut b, DICTIONARY);
            b
        };
        match fuzz::check_detection(&mut v, &input, now_s) {
            Ok(ok) => passed += u64::from(ok),
            Err(why) => fail("detection validator", &input, why),
        }
    }
    add(&mut c, &v.counters());
    let reasons: Vec<String> = boxtrack::detection::DropReason::ALL
        .iter()
        .filter(|r| c.frames_dropped(**r) > 0)
        .map(|r| format!("{} {}", r.name(), c.frames_dropped(*r)))
        .collect();
    report("detection validator", n, passed, &format!("(dropped: {})", reasons.join(", ")), t0);

    let t0 = Instant::now();
    let mut rng = Rng::new(seed, 3);
    let mut passed = 0u64;
    for i in 0..config_n {
        let input = if i % 2 == 0 {
            random_bytes(&mut rng, 400)
        } else {
            let mut b = seeds::CONFIG.as_bytes().to_vec();
            fuzz::mutate(&mut rng, &mut b, DICTIONARY);
            b
        };
        match fuzz::check_config(&String::from_utf8_lossy(&input)) {
            Ok(ok) => passed += u64::from(ok),
            Err(why) => fail("config loader", &input, why),
        }
    }
    report("config loader", config_n, passed, "", t0);
}
