//! Our `URScript` servo program, `lifd_servo` (`docs/rtde.md` §8), generated from its parameters.
//!
//! The program runs on the controller and is the other half of the register protocol the loop
//! speaks (register base `b`, default 24; the simulator's emulator in
//! `python/lifd/sim/programs.py` implements the same protocol):
//!
//! * inputs, written by the loop every tick: `input_int_register_b` sequence number (+1 per
//!   tick, also the RTDE watchdog variable), `input_int_register_b+1` mode (0 hold, 1 servoj,
//!   2 stop), `input_double_register_b..b+5` target q [rad], `b+6` servoj `t` [s], `b+7`
//!   lookahead [s], `b+8` gain, `b+9` stop deceleration [rad/s²];
//! * outputs: `output_int_register_b` state (0 not running, 1 ready, 2 servoing, 3 stopping,
//!   -1 step too fast, -2 target not finite, -3 unknown mode), `output_int_register_b+1` the
//!   last sequence number consumed (the echo the loop measures command latency and loss
//!   with), `output_double_register_b` program time of that consumption [s].
//!
//! A command takes effect only with a new sequence number. `rtde_set_watchdog` on the
//! sequence register stops the program when the loop stops writing for more than `1 / f_min`.

use std::fmt::Write as _;

use crate::{InputError, Result};

/// First line of the program; the simulator recognises the program by it.
pub const HEADER: &str = "# lifd_servo v1";
/// Script state: ready (hold).
pub const STATE_READY: i32 = 1;
/// Script state: servoing.
pub const STATE_SERVOING: i32 = 2;
/// Script state: stopping.
pub const STATE_STOPPING: i32 = 3;
/// Mode register: hold (no new motion; the last servo target stands).
pub const MODE_HOLD: i32 = 0;
/// Mode register: `servoj` to the target.
pub const MODE_SERVOJ: i32 = 1;
/// Mode register: `stopj` with the given deceleration.
pub const MODE_STOP: i32 = 2;

/// The parameters of the generated program.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScriptConfig {
    /// First register of the protocol (the program uses `base..base+9` inputs and
    /// `base..base+1` outputs); 24 keeps clear of the fieldbus range 0..23.
    pub base: u8,
    /// RTDE watchdog minimum frequency [Hz] on the sequence register; the program stops when
    /// no new sequence number arrives for `1 / watchdog_hz` seconds.
    pub watchdog_hz: f64,
    /// Largest accepted `max |Δq| / t` of one step [rad/s]; faster steps are refused (state -1).
    pub max_speed: f64,
}

impl Default for ScriptConfig {
    fn default() -> Self {
        Self {
            base: 24,
            watchdog_hz: 10.0,
            max_speed: 20.0,
        }
    }
}

impl ScriptConfig {
    /// Checks the parameters.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for a base above 38 (no room for 10 registers below 48), or
    /// a non-positive or non-finite watchdog frequency or speed.
    pub fn validate(&self) -> Result<()> {
        if self.base > 38 {
            return Err(InputError::InvalidArgument(format!(
                "script register base {} leaves no room for 10 registers (at most 38)",
                self.base
            ))
            .into());
        }
        for (name, v) in [
            ("watchdog_hz", self.watchdog_hz),
            ("max_speed", self.max_speed),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(InputError::InvalidArgument(format!(
                    "script {name} must be positive and finite, got {v}"
                ))
                .into());
            }
        }
        Ok(())
    }

    /// The input recipe the loop writes every tick, in package order (two `INT32`, then ten
    /// `DOUBLE`).
    #[must_use]
    pub fn input_names(&self) -> Vec<String> {
        let b = usize::from(self.base);
        let mut names = vec![
            format!("input_int_register_{b}"),
            format!("input_int_register_{}", b + 1),
        ];
        names.extend((b..b + 10).map(|i| format!("input_double_register_{i}")));
        names
    }

    /// The output registers the program writes: state, sequence echo, echo time.
    #[must_use]
    pub fn output_names(&self) -> [String; 3] {
        let b = usize::from(self.base);
        [
            format!("output_int_register_{b}"),
            format!("output_int_register_{}", b + 1),
            format!("output_double_register_{b}"),
        ]
    }
}

/// The `URScript` text of the `lifd_servo` program for `config` (a `def lifd_servo(): ... end`
/// block after the header comment, ending in a newline).
///
/// # Errors
/// As [`ScriptConfig::validate`].
pub fn servo_program(config: &ScriptConfig) -> Result<String> {
    config.validate()?;
    let b = usize::from(config.base);
    let mut s = String::with_capacity(4096);
    // `write!` into a String cannot fail; the results are ignored on purpose.
    let _ = writeln!(s, "{HEADER} base={b} max_speed={}", fmt_f(config.max_speed));
    s.push_str("def lifd_servo():\n");
    let _ = writeln!(
        s,
        "  rtde_set_watchdog(\"input_int_register_{b}\", {}, \"stop\")",
        fmt_f(config.watchdog_hz)
    );
    let _ = writeln!(s, "  global last_seq = read_input_integer_register({b})");
    let _ = writeln!(s, "  global state = {STATE_READY}");
    s.push_str("  global prog_time = 0.0\n");
    s.push_str("  global q_last = get_actual_joint_positions()\n");
    let _ = writeln!(s, "  write_output_integer_register({b}, {STATE_READY})");
    s.push_str("  while True:\n");
    s.push_str("    dt = get_steptime()\n");
    let _ = writeln!(s, "    seq = read_input_integer_register({b})");
    s.push_str("    if seq != last_seq:\n");
    s.push_str("      last_seq = seq\n");
    let _ = writeln!(s, "      write_output_integer_register({}, seq)", b + 1);
    let _ = writeln!(s, "      write_output_float_register({b}, prog_time)");
    let _ = writeln!(s, "      mode = read_input_integer_register({})", b + 1);
    let _ = writeln!(s, "      if mode == {MODE_SERVOJ}:");
    let reads: Vec<String> = (b..b + 6)
        .map(|i| format!("read_input_float_register({i})"))
        .collect();
    let _ = writeln!(s, "        q = [{}]", reads.join(", "));
    let _ = writeln!(s, "        t = read_input_float_register({})", b + 6);
    s.push_str("        if t <= 0:\n          t = dt\n        end\n");
    let _ = writeln!(s, "        la = read_input_float_register({})", b + 7);
    s.push_str("        la = max(0.03, min(0.2, la))\n");
    let _ = writeln!(s, "        gain = read_input_float_register({})", b + 8);
    s.push_str("        gain = max(100, min(2000, gain))\n");
    s.push_str("        finite = True\n        step = 0.0\n        j = 0\n");
    s.push_str("        while j < 6:\n");
    s.push_str("          if q[j] != q[j]:\n            finite = False\n          end\n");
    s.push_str("          step = max(step, norm(q[j] - q_last[j]))\n");
    s.push_str("          j = j + 1\n        end\n");
    s.push_str("        if not finite:\n          state = -2\n          sync()\n");
    let _ = writeln!(
        s,
        "        elif step / t > {}:\n          state = -1\n          sync()",
        fmt_f(config.max_speed)
    );
    let _ = writeln!(s, "        else:\n          state = {STATE_SERVOING}");
    let _ = writeln!(s, "          write_output_integer_register({b}, state)");
    s.push_str("          q_last = q\n          servoj(q, 0, 0, t, la, gain)\n");
    s.push_str("          dt = t\n        end\n");
    let _ = writeln!(s, "      elif mode == {MODE_STOP}:");
    let _ = writeln!(s, "        dec = read_input_float_register({})", b + 9);
    s.push_str("        if not (dec > 0):\n          dec = 4.0\n        end\n");
    let _ = writeln!(
        s,
        "        write_output_integer_register({b}, {STATE_STOPPING})"
    );
    s.push_str("        stopj(dec)\n        q_last = get_actual_joint_positions()\n");
    let _ = writeln!(s, "        state = {STATE_READY}");
    let _ = writeln!(s, "      elif mode == {MODE_HOLD}:");
    let _ = writeln!(s, "        state = {STATE_READY}\n        sync()");
    s.push_str("      else:\n        state = -3\n        sync()\n      end\n");
    s.push_str("    else:\n      sync()\n    end\n");
    let _ = writeln!(s, "    write_output_integer_register({b}, state)");
    s.push_str("    prog_time = prog_time + dt\n");
    s.push_str("  end\nend\n");
    Ok(s)
}

/// The program that replaces `lifd_servo` to end it: a controlled stop, then the program ends.
#[must_use]
pub fn stop_program(deceleration: f64) -> String {
    let dec = if deceleration.is_finite() && deceleration > 0.0 {
        deceleration
    } else {
        4.0
    };
    format!("def lifd_stop():\n  stopj({})\nend\n", fmt_f(dec))
}

/// A float as `URScript` reads it (always with a decimal point).
fn fmt_f(v: f64) -> String {
    let text = format!("{v}");
    if text.contains('.') || text.contains('e') {
        text
    } else {
        format!("{text}.0")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_and_watchdog_name_the_base_register() {
        let cfg = ScriptConfig {
            base: 30,
            watchdog_hz: 12.5,
            max_speed: 15.0,
        };
        let text = servo_program(&cfg).expect("valid config");
        let first = text.lines().next().expect("a first line");
        assert_eq!(first, "# lifd_servo v1 base=30 max_speed=15.0");
        assert!(text.contains("rtde_set_watchdog(\"input_int_register_30\", 12.5, \"stop\")"));
        assert!(text.contains("read_input_float_register(39)"));
        assert!(!text.contains("read_input_float_register(40)"));
        assert!(text.contains("write_output_integer_register(31, seq)"));
        assert!(text.contains("elif step / t > 15.0:"));
        assert!(text.ends_with("end\n"));
    }

    #[test]
    fn blocks_balance() {
        let text = servo_program(&ScriptConfig::default()).expect("valid config");
        let mut depth = 0_i32;
        for line in text.lines().map(str::trim) {
            let opens = line.starts_with("def ")
                || line.starts_with("while ")
                || (line.starts_with("if ") && line.ends_with(':'));
            if opens {
                depth += 1;
            } else if line == "end" {
                depth -= 1;
            }
            assert!(depth >= 0, "an `end` without a block: {line}");
        }
        assert_eq!(depth, 0);
    }

    #[test]
    fn recipe_names_follow_the_base() {
        let cfg = ScriptConfig::default();
        let names = cfg.input_names();
        assert_eq!(names.len(), 12);
        assert_eq!(names[0], "input_int_register_24");
        assert_eq!(names[1], "input_int_register_25");
        assert_eq!(names[2], "input_double_register_24");
        assert_eq!(names[11], "input_double_register_33");
        assert_eq!(cfg.output_names()[2], "output_double_register_24");
    }

    #[test]
    fn bad_parameters_are_refused() {
        let mut cfg = ScriptConfig {
            base: 39,
            ..ScriptConfig::default()
        };
        assert!(servo_program(&cfg).is_err());
        cfg.base = 24;
        cfg.watchdog_hz = f64::NAN;
        assert!(servo_program(&cfg).is_err());
        cfg.watchdog_hz = 10.0;
        cfg.max_speed = 0.0;
        assert!(servo_program(&cfg).is_err());
    }

    #[test]
    fn stop_program_is_one_block() {
        assert_eq!(stop_program(2.0), "def lifd_stop():\n  stopj(2.0)\nend\n");
        assert!(stop_program(f64::NAN).contains("stopj(4.0)"));
    }
}
