//! `--session-ttl` values: seconds (`3600`), or numbers with units `d h m s ms` run
//! together (`24h`, `1h30m`, `90s`); `off`/`never`/`0` mean sessions never expire.

use std::time::Duration;

/// Parses a TTL; `Ok(None)` means no expiry.
pub fn parse_ttl(text: &str) -> Result<Option<Duration>, String> {
    let t = text.trim().to_ascii_lowercase();
    if matches!(t.as_str(), "off" | "never" | "none" | "0") {
        return Ok(None);
    }
    let d = parse_duration(&t)?;
    Ok((!d.is_zero()).then_some(d))
}

fn parse_duration(t: &str) -> Result<Duration, String> {
    let bad = || format!("{t:?} is not a duration (e.g. 3600, 90s, 30m, 24h, 7d, 1h30m, off)");
    if t.is_empty() {
        return Err(bad());
    }
    if let Ok(secs) = t.parse::<u64>() {
        return Ok(Duration::from_secs(secs));
    }
    let mut total = Duration::ZERO;
    let mut rest = t;
    while !rest.is_empty() {
        let digits = rest.find(|c: char| !c.is_ascii_digit()).ok_or_else(bad)?;
        let n: u64 = rest[..digits].parse().map_err(|_| bad())?;
        rest = &rest[digits..];
        let unit_len = rest.find(|c: char| c.is_ascii_digit()).unwrap_or(rest.len());
        let millis_per = match &rest[..unit_len] {
            "ms" => 1,
            "s" | "sec" => 1_000,
            "m" | "min" => 60_000,
            "h" => 3_600_000,
            "d" => 86_400_000,
            _ => return Err(bad()),
        };
        rest = &rest[unit_len..];
        let part = n.checked_mul(millis_per).ok_or_else(bad)?;
        total = total.checked_add(Duration::from_millis(part)).ok_or_else(bad)?;
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units_and_plain_seconds() {
        let s = |n| Some(Duration::from_secs(n));
        assert_eq!(parse_ttl("3600").unwrap(), s(3600));
        assert_eq!(parse_ttl("24h").unwrap(), s(86_400));
        assert_eq!(parse_ttl("1h30m").unwrap(), s(5_400));
        assert_eq!(parse_ttl("7d").unwrap(), s(604_800));
        assert_eq!(parse_ttl("1500ms").unwrap(), Some(Duration::from_millis(1500)));
        assert_eq!(parse_ttl(" 90S ").unwrap(), s(90));
    }

    #[test]
    fn off_and_errors() {
        for off in ["off", "never", "0", "0s"] {
            assert_eq!(parse_ttl(off).unwrap(), None, "{off}");
        }
        for bad in ["", "h", "12x", "1.5h", "-3", "99999999999999999999d"] {
            assert!(parse_ttl(bad).is_err(), "{bad}");
        }
    }
}
