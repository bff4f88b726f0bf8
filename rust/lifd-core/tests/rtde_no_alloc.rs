//! The RTDE hot path the real-time loop runs every tick does not allocate: draining a burst of
//! output packages from the decoder, decoding the newest one into a reused value slice, and
//! encoding an input package into a reused buffer.
//!
//! This lives in its own test binary because it installs a counting global allocator.
use lifd_core::control::protocol::{Decoder, ProtocolVersion, Reply};
use lifd_core::control::recipe::{Direction, FieldType, Recipe, Value};

mod support;
use support::{allocations_during as allocations, Counting};

#[global_allocator]
static ALLOCATOR: Counting = Counting;

#[test]
fn control_rtde_hot_path_does_not_allocate() {
    // The lifd servo recipes of docs/rtde.md §8: state out, recipe C in.
    let output = Recipe::new(
        Direction::Output,
        Some(1),
        [
            ("timestamp", FieldType::Double),
            ("actual_q", FieldType::Vector6d),
            ("actual_qd", FieldType::Vector6d),
            ("runtime_state", FieldType::Uint32),
            ("safety_status_bits", FieldType::Uint32),
            ("output_int_register_24", FieldType::Int32),
            ("output_int_register_25", FieldType::Int32),
            ("output_double_register_24", FieldType::Double),
        ],
    )
    .unwrap();
    let mut input_fields = vec![
        ("input_int_register_24".to_owned(), FieldType::Int32),
        ("input_int_register_25".to_owned(), FieldType::Int32),
    ];
    input_fields
        .extend((24..=33).map(|n| (format!("input_double_register_{n}"), FieldType::Double)));
    let input = Recipe::new(Direction::Input, Some(1), input_fields).unwrap();

    // Setup (may allocate): a burst of three output packages, the reused buffers.
    let mut stream = Vec::new();
    for tick in 0..3 {
        let mut values = output.zero_values();
        values[0] = Value::Double(100.0 + f64::from(tick) * 0.008);
        stream.extend(output.encode(&values).unwrap());
    }
    let mut decoder = Decoder::new();
    let mut state = output.zero_values();
    let mut command = input.zero_values();
    let mut packet = vec![0u8; input.package_len()];
    let ts = output.require("timestamp", FieldType::Double).unwrap();

    let mut last = 0.0;
    let mut written = 0;
    let n = allocations(|| {
        for seq in 0..100 {
            // Split reads: the burst arrives in two pieces.
            let (a, b) = stream.split_at(stream.len() / 2 + seq % 7);
            for piece in [a, b] {
                let spare = decoder.spare_mut();
                spare[..piece.len()].copy_from_slice(piece);
                decoder.commit(piece.len()).unwrap();
            }
            let burst = decoder.drain_newest_data(|_| Ok(())).unwrap();
            assert_eq!(burst.skipped, 2);
            let Some(frame) = burst.newest else {
                panic!("no data")
            };
            let Ok(Reply::DataPackage { recipe_id, values }) =
                Reply::decode(frame, ProtocolVersion::V2)
            else {
                panic!("not a data package")
            };
            output.decode_into(recipe_id, values, &mut state).unwrap();
            last = state[ts].as_f64().unwrap_or_default();

            command[0] = Value::Int32(seq as i32);
            command[1] = Value::Int32(1);
            for (slot, q) in command[2..8].iter_mut().zip([0.1; 6]) {
                *slot = Value::Double(q);
            }
            written = input.encode_into(&command, &mut packet).unwrap();
        }
    });
    assert_eq!(n, 0, "the hot path allocated {n} times");
    assert!((last - 100.016).abs() < 1e-12);
    assert_eq!(written, 3 + 1 + 2 * 4 + 10 * 8);
    // The counter does count: a Vec allocates.
    assert_eq!(allocations(|| drop(std::hint::black_box(vec![1u8; 8]))), 1);
}
