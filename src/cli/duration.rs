//! Durations on the command line (`train --time-budget`): `2h`, `45m`, `90s`, `1.5h`, or a sum
//! of them such as `2h10m` or `1h 30m`.

use std::time::Duration;

/// A clap value parser: a positive, finite duration; a bare number is seconds, but only on
/// its own (`2h30` is ambiguous).
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let text = s.trim();
    let bad = || format!("`{text}` is not a duration like 2h, 45m, 90s or 2h10m");
    let mut rest = text;
    let mut secs = 0.0;
    while !rest.is_empty() {
        let num_end = rest.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(rest.len());
        let (num, tail) = rest.split_at(num_end);
        let unit_end = tail.find(|c: char| !c.is_ascii_alphabetic()).unwrap_or(tail.len());
        let (unit, tail) = tail.split_at(unit_end);
        let v: f64 = num.parse().map_err(|_| bad())?;
        secs += v * match unit {
            "h" => 3600.0,
            "m" | "min" => 60.0,
            "s" => 1.0,
            "" if num_end == rest.len() && secs == 0.0 => 1.0,
            "" => return Err(bad()),
            _ => return Err(format!("unknown unit `{unit}` in `{text}` (use h, m or s)")),
        };
        rest = tail.trim_start();
    }
    if !(secs > 0.0 && secs.is_finite()) {
        return Err(format!("`{text}` must be a positive duration"));
    }
    Ok(Duration::from_secs_f64(secs))
}

#[cfg(test)]
mod tests {
    use super::parse_duration;

    #[test]
    fn durations_parse_alone_and_summed() {
        let secs = |s: &str| parse_duration(s).map(|d| d.as_secs_f64());
        assert_eq!(secs("2h"), Ok(7200.0));
        assert_eq!(secs("45m"), Ok(2700.0));
        assert_eq!(secs("90s"), Ok(90.0));
        assert_eq!(secs("90"), Ok(90.0));
        assert_eq!(secs("1.5h"), Ok(5400.0));
        assert_eq!(secs("2h10m"), Ok(7800.0));
        assert_eq!(secs(" 1h 30m 15s "), Ok(5415.0));
        assert_eq!(secs("10min"), Ok(600.0));
        for bad in ["", "h", "2x", "2h30", "-5m", "0s", "1..5h", "m5"] {
            assert!(parse_duration(bad).is_err(), "{bad:?} should be refused");
        }
        assert!(parse_duration("2d").unwrap_err().contains("unknown unit `d`"));
    }

    #[test]
    fn what_is_wrong_is_named() {
        assert_eq!(parse_duration("2h30").unwrap_err(), "`2h30` is not a duration like 2h, 45m, 90s or 2h10m");
        assert_eq!(parse_duration("0m").unwrap_err(), "`0m` must be a positive duration");
        // Seconds past f64's range are refused, not passed to `Duration` (which would panic).
        let huge = format!("1{}s", "0".repeat(400));
        assert_eq!(parse_duration(&huge).unwrap_err(), format!("`{huge}` must be a positive duration"));
    }
}
