//! Time helpers: seconds in the config become nanoseconds once, and times in messages print
//! the way `quovla inspect` prints them (seconds since the Unix epoch, nanosecond digits).

/// `1717000601.200000000`: seconds since the Unix epoch with all nine digits, so a time in an
/// error can be found in `quovla cat` output.
pub(crate) fn fmt_ns(ns: u64) -> String {
    format!("{}.{:09} s", ns / 1_000_000_000, ns % 1_000_000_000)
}

/// Seconds (validated finite and non-negative by the config) to nanoseconds.
pub(crate) fn secs_to_ns(s: f64) -> u64 {
    // The config bounds every duration to at most a day, so this never saturates in practice;
    // `as` saturates rather than wrapping if it ever did.
    (s * 1e9).round() as u64
}

/// Reads `header.stamp` in either dialect: ROS1 `time` (sec, nsec) or ROS2
/// `builtin_interfaces/Time` (sec: int32, nanosec: uint32). `Err` carries the stamp as text
/// when it cannot be a time (negative seconds, nanoseconds ≥ 1e9, zero).
pub(crate) fn header_stamp(value: &quovla_rosmsg::Value<'_>) -> Option<Result<u64, String>> {
    use quovla_rosmsg::Value;
    let stamp = value.path("header.stamp")?;
    let (sec, nsec): (i64, i64) = match stamp.as_ref() {
        Value::Time { sec, nsec } => (i64::from(*sec), i64::from(*nsec)),
        Value::Message(m) => {
            let sec = m.field("sec")?.as_i64()?;
            let nsec = m.field("nanosec").or_else(|| m.field("nsec"))?.as_i64()?;
            (sec, nsec)
        }
        _ => return None,
    };
    let text = || format!("{{sec: {sec}, nanosec: {nsec}}}");
    if sec < 0 || !(0..1_000_000_000).contains(&nsec) || (sec == 0 && nsec == 0) {
        return Some(Err(text()));
    }
    // sec < 2^31 for int32 and < 2^32 for ROS1 uint32: the product fits in u64.
    Some(Ok(sec as u64 * 1_000_000_000 + nsec as u64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_and_converts() {
        assert_eq!(fmt_ns(1_717_000_601_200_000_000), "1717000601.200000000 s");
        assert_eq!(fmt_ns(5), "0.000000005 s");
        assert_eq!(secs_to_ns(0.25), 250_000_000);
        assert_eq!(secs_to_ns(0.1), 100_000_000);
    }
}
