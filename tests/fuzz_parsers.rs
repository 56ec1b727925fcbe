//! Property tests of the three input parsers (the properties: `boxtrack::fuzz`): the link
//! frame parser with the inbound filter, the detection JSON validator, the configuration
//! loader — on arbitrary input and on mutations of valid input. CI-sized (a few seconds);
//! the long run is `cargo run --release --example fuzz -- N`.

use boxtrack::fuzz::{self, seeds};
use boxtrack::sim::rng::Rng;
use proptest::prelude::*;

const NOW_S: f64 = 1.8e9;

fn cases(n: u32) -> ProptestConfig {
    ProptestConfig { cases: n, failure_persistence: None, ..ProptestConfig::default() }
}

proptest! {
    #![proptest_config(cases(2000))]

    #[test]
    fn frame_parser_on_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..2048),
                                       chunks in proptest::collection::vec(1usize..300, 1..8),
                                       datagrams in any::<bool>()) {
        fuzz::check_frames(&bytes, &chunks, datagrams).map_err(TestCaseError::fail)?;
    }

    /// Random bytes that mostly start like MAVLink frames, so the header, CRC and length
    /// paths are taken, not only the scan for a start byte.
    #[test]
    fn frame_parser_on_frame_shaped_bytes(parts in proptest::collection::vec(
            (prop_oneof![Just(0xFDu8), Just(0xFEu8)], proptest::collection::vec(any::<u8>(), 0..300)), 0..12),
                                          chunks in proptest::collection::vec(1usize..64, 1..4)) {
        let bytes: Vec<u8> = parts.into_iter().flat_map(|(stx, rest)| std::iter::once(stx).chain(rest)).collect();
        fuzz::check_frames(&bytes, &chunks, false).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn frame_parser_on_mutated_valid_streams(seed in any::<u64>(), chunks in proptest::collection::vec(1usize..300, 1..8)) {
        let mut rng = Rng::new(seed, 1);
        let mut bytes = seeds::frames();
        fuzz::mutate(&mut rng, &mut bytes, &[]);
        fuzz::check_frames(&bytes, &chunks, false).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn detection_validator_on_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let mut v = fuzz::validator();
        fuzz::check_detection(&mut v, &bytes, NOW_S).map_err(TestCaseError::fail)?;
    }

    /// JSON-shaped text from a grammar of the datagram's own keys and hostile numbers.
    #[test]
    fn detection_validator_on_json_shaped_text(
            t in prop_oneof![Just("1.8e9".to_owned()), Just("NaN".to_owned()), Just("1e309".to_owned()),
                             Just("\"x\"".to_owned()), any::<f64>().prop_map(|x| format!("{x:?}"))],
            coords in proptest::collection::vec(prop_oneof![any::<f64>().prop_map(|x| format!("{x:?}")),
                                                             (-100i64..800).prop_map(|x| x.to_string()),
                                                             Just("null".to_owned()), Just("1e400".to_owned())], 4),
            n in 0usize..40) {
        let b = format!(r#"{{"x0": {}, "y0": {}, "x1": {}, "y1": {}}}"#, coords[0], coords[1], coords[2], coords[3]);
        let boxes = vec![b; n].join(",");
        let text = format!(r#"{{"t": {t}, "w": 640, "h": 480, "detections": [{boxes}]}}"#);
        let mut v = fuzz::validator();
        fuzz::check_detection(&mut v, text.as_bytes(), NOW_S).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn detection_validator_on_mutated_valid_datagrams(seed in any::<u64>()) {
        let mut rng = Rng::new(seed, 2);
        let mut v = fuzz::validator();
        // A sequence, so the per-sender order and duplicate checks are exercised too.
        for i in 0..8 {
            let mut bytes = seeds::detection(NOW_S - 1.0 + i as f64 * 0.03);
            fuzz::mutate(&mut rng, &mut bytes, fuzz::DICTIONARY);
            fuzz::check_detection(&mut v, &bytes, NOW_S).map_err(TestCaseError::fail)?;
        }
    }
}

proptest! {
    // The TOML loader is slower per case (the whole RunConfig); fewer cases.
    #![proptest_config(cases(300))]

    #[test]
    fn config_loader_on_arbitrary_text(text in "\\PC{0,400}") {
        fuzz::check_config(&text).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn config_loader_on_mutated_valid_files(seed in any::<u64>()) {
        let mut rng = Rng::new(seed, 3);
        let mut bytes = seeds::CONFIG.as_bytes().to_vec();
        fuzz::mutate(&mut rng, &mut bytes, fuzz::DICTIONARY);
        let text = String::from_utf8_lossy(&bytes);
        fuzz::check_config(&text).map_err(TestCaseError::fail)?;
    }
}

#[test]
fn the_seeds_are_valid() {
    let out = fuzz::check_frames(&seeds::frames(), &[7], false).unwrap();
    assert_eq!((out.frames, out.accepted), (12, 12));
    let mut v = fuzz::validator();
    assert!(fuzz::check_detection(&mut v, &seeds::detection(NOW_S), NOW_S).unwrap());
    assert!(fuzz::check_config(seeds::CONFIG).unwrap());
}
