//! Durations the command lines take in seconds (`--timeout 2.5`, `--stage-secs 60`).
//!
//! One parser for both binaries, so that no flag turns `1e19`, `inf` or `-1` into a panic in
//! `Duration::from_secs_f64` or in an `Instant` addition later: clap prints the reason and exits.

use std::time::Duration;

/// The longest duration a flag takes: a day. A request timeout or a load stage beyond it is a
/// typo, and every deadline computed from it stays far inside what an `Instant` can hold.
pub const MAX: Duration = Duration::from_secs(24 * 60 * 60);

/// `text` as a duration of 0 to [`MAX`] seconds, fractions allowed.
pub fn parse(text: &str) -> Result<Duration, String> {
    let seconds: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a number of seconds"))?;
    if !(0.0..=MAX.as_secs_f64()).contains(&seconds) {
        return Err(format!(
            "{text:?} seconds is outside 0 to {} (a day)",
            MAX.as_secs()
        ));
    }
    Duration::try_from_secs_f64(seconds).map_err(|error| format!("{text:?}: {error}"))
}

/// [`parse`], refusing zero: a length of time something must run for.
pub fn parse_positive(text: &str) -> Result<Duration, String> {
    match parse(text)? {
        Duration::ZERO => Err(format!("{text:?} seconds: it must be above 0")),
        duration => Ok(duration),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seconds_within_a_day_parse_and_everything_else_is_refused() {
        assert_eq!(parse("2.5"), Ok(Duration::from_millis(2500)));
        assert_eq!(parse(" 0 "), Ok(Duration::ZERO));
        assert_eq!(parse("86400"), Ok(MAX));
        for bad in ["-1", "1e19", "1e300", "inf", "NaN", "", "ten", "86400.5"] {
            let error = parse(bad).expect_err(bad);
            assert!(error.contains(&format!("{bad:?}")), "{bad}: {error}");
        }
        assert_eq!(parse_positive("0.5"), Ok(Duration::from_millis(500)));
        assert!(parse_positive("0").unwrap_err().contains("above 0"));
        assert!(parse_positive("inf").is_err());
    }
}
