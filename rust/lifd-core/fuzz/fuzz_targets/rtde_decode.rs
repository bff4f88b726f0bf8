//! Arbitrary bytes through the RTDE streaming decoder and every package parser.
//!
//! Input layout: byte 0 picks the package size limit and the drain mode, byte 1 the read size
//! the stream is cut into, the rest is the byte stream. Besides "no panic, no unbounded
//! allocation" it checks that everything that decodes re-encodes to the same bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use lifd_core::control::protocol::{Decoder, Frame, ProtocolVersion, Reply, Request};
use lifd_core::control::recipe::{split_names, Direction, FieldType, Recipe, TypeAnswer};

const VERSIONS: [ProtocolVersion; 2] = [ProtocolVersion::V1, ProtocolVersion::V2];

/// Recipes a data package is tried against: `docs/rtde.md` §2's golden output recipe, one field of
/// every type, and `docs/rtde.md` §8's servo input recipe C.
fn recipes() -> Vec<Recipe> {
    let golden = Recipe::new(
        Direction::Output,
        Some(1),
        [
            ("timestamp", FieldType::Double),
            ("actual_q", FieldType::Vector6d),
        ],
    )
    .expect("valid recipe");
    let every = Recipe::new(
        Direction::Output,
        None,
        FieldType::ALL
            .iter()
            .enumerate()
            .map(|(i, &t)| (format!("f{i}"), t)),
    )
    .expect("valid recipe");
    let mut servo = vec![
        ("input_int_register_24".to_owned(), FieldType::Int32),
        ("input_int_register_25".to_owned(), FieldType::Int32),
    ];
    servo.extend((24..=33).map(|n| (format!("input_double_register_{n}"), FieldType::Double)));
    let servo = Recipe::new(Direction::Input, Some(1), servo).expect("valid recipe");
    vec![golden, every, servo]
}

fn check_frame(frame: Frame<'_>, max_len: usize, recipes: &[Recipe]) {
    assert!(frame.encoded_len() <= max_len);
    let mut original = Vec::new();
    lifd_core::control::protocol::write_package(
        &mut original,
        frame.package_type,
        &[frame.payload],
    )
    .expect("a decoded frame fits a package");
    for version in VERSIONS {
        if let Ok(reply) = Reply::decode(frame, version) {
            assert_eq!(
                reply.encode(version).expect("decoded reply re-encodes"),
                original
            );
            match reply {
                Reply::DataPackage { recipe_id, values } => {
                    for recipe in recipes {
                        if let Ok(decoded) = recipe.decode(recipe_id, values) {
                            let again = recipe.encode(&decoded).expect("decoded values re-encode");
                            assert_eq!(again[again.len() - values.len()..], *values);
                        }
                    }
                }
                Reply::SetupOutputs { recipe_id, types } => {
                    setup(Direction::Output, recipe_id, types);
                }
                Reply::SetupInputs { recipe_id, types } => {
                    setup(Direction::Input, Some(recipe_id), types);
                }
                _ => {}
            }
        }
        if let Ok(request) = Request::decode(frame, version) {
            // Decoding accepts frequencies that encoding refuses (NaN, <= 0).
            if let Ok(bytes) = request.encode(version) {
                assert_eq!(bytes, original);
            }
            if let Request::SetupOutputs { names, .. } | Request::SetupInputs { names } = request {
                assert!(split_names(names).all(|n| !n.is_empty()));
            }
        }
    }
}

/// A setup reply's types against as many made-up names, and against one name too few.
fn setup(direction: Direction, recipe_id: Option<u8>, types: &str) {
    let count = types.split(',').count();
    let names: Vec<String> = (0..count).map(|i| format!("v{i}")).collect();
    let all_typed = types
        .split(',')
        .all(|t| matches!(TypeAnswer::parse(t), Ok(TypeAnswer::Type(_))));
    let result = Recipe::from_setup_reply(direction, &names, recipe_id, types);
    if let Ok(recipe) = &result {
        assert_eq!(recipe.types_list(), types);
    } else if all_typed && (direction == Direction::Output || recipe_id.is_some()) {
        // Only the package-size or name-list limits can refuse a fully typed reply.
        assert!(matches!(
            result,
            Err(lifd_core::Error::Input(
                lifd_core::InputError::InvalidArgument(_)
            ))
        ));
    }
    let _ = Recipe::from_setup_reply(
        direction,
        &names[..count.saturating_sub(1)],
        recipe_id,
        types,
    );
}

fuzz_target!(|data: &[u8]| {
    let (Some(&mode), Some(&chunk)) = (data.first(), data.get(1)) else {
        return;
    };
    let stream = &data[2..];
    let max_len = match mode & 0x3 {
        0 => lifd_core::control::protocol::MAX_PACKAGE_LEN,
        1 => 4096,
        2 => 64,
        _ => 3,
    };
    let newest_mode = mode & 0x4 != 0;
    let chunk = usize::from(chunk).max(1);
    let recipes = recipes();
    let mut decoder = Decoder::with_max_package_len(max_len).expect("valid limit");
    for piece in stream.chunks(chunk) {
        let mut rest = piece;
        let mut failed = false;
        while !rest.is_empty() && !failed {
            let n = decoder.feed(rest);
            rest = &rest[n..];
            assert!(decoder.buffered() <= decoder.capacity());
            if newest_mode {
                match decoder.drain_newest_data(|f| {
                    check_frame(f, max_len, &recipes);
                    Ok(())
                }) {
                    Ok(burst) => {
                        if let Some(f) = burst.newest {
                            check_frame(f, max_len, &recipes);
                        }
                    }
                    Err(_) => failed = true,
                }
            } else {
                loop {
                    match decoder.next_frame() {
                        Ok(Some(f)) => check_frame(f, max_len, &recipes),
                        Ok(None) => break,
                        Err(_) => {
                            failed = true;
                            break;
                        }
                    }
                }
            }
            // A stuck decoder (full buffer, no frame, no error) would be a bug.
            assert!(failed || n > 0 || rest.is_empty());
        }
        if failed {
            // Framing errors are sticky.
            assert!(decoder.next_frame().is_err());
            return;
        }
    }
});
