//! Times as the store keeps them: RFC 3339 UTC text with milliseconds,
//! fixed width, so that text order is time order in both SQL dialects.

use std::time::{Duration, SystemTime};

/// A time as the database stores it.
pub fn stored_time(at: SystemTime) -> String {
    humantime::format_rfc3339_millis(at).to_string()
}

/// An RFC 3339 time (`Z` or a `±hh:mm` offset) in the stored form, for
/// comparing with stored times; `None` when `text` is not one.
pub fn parse_time(text: &str) -> Option<String> {
    let (local, offset_s) = split_offset(text)?;
    let local = parse_local(&local)?;
    let utc = if offset_s >= 0 {
        local.checked_sub(Duration::from_secs(offset_s as u64))
    } else {
        local.checked_add(Duration::from_secs(offset_s.unsigned_abs()))
    };
    // Every stored time is after 1970: an earlier bound compares with them
    // exactly as the epoch does (and the epoch can be written).
    utc.map(|t| stored_time(t.max(SystemTime::UNIX_EPOCH)))
}

/// Seconds in 400 Gregorian years, which repeat the calendar exactly.
const GREGORIAN_CYCLE_S: u64 = 146_097 * 86_400;

/// A zone-less RFC 3339 time; years before 1970 (which `humantime` does not
/// read) are read 400·k years later, where the calendar is the same, and
/// moved back.
fn parse_local(text: &str) -> Option<SystemTime> {
    let year: u64 = text.get(..4)?.parse().ok()?;
    let cycles = 1970u64.saturating_sub(year).div_ceil(400);
    let shifted = format!("{:04}{}", year + 400 * cycles, text.get(4..)?);
    let at = humantime::parse_rfc3339_weak(&shifted).ok()?;
    at.checked_sub(Duration::from_secs(cycles * GREGORIAN_CYCLE_S))
}

/// `text` without its zone, and the zone's offset east of UTC in seconds.
fn split_offset(text: &str) -> Option<(String, i64)> {
    if let Some(local) = text.strip_suffix(['Z', 'z']) {
        return Some((local.to_string(), 0));
    }
    let split = text.len().checked_sub(6)?;
    let (local, zone) = (text.get(..split)?, text.get(split..)?);
    let sign = match zone.as_bytes()[0] {
        b'+' => 1,
        b'-' => -1,
        _ => return None,
    };
    let (hours, minutes) = zone[1..].split_once(':')?;
    let (hours, minutes): (i64, i64) = (hours.parse().ok()?, minutes.parse().ok()?);
    (hours < 24 && minutes < 60).then(|| (local.to_string(), sign * (hours * 3600 + minutes * 60)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_are_normalised_to_the_stored_form() {
        for (text, stored) in [
            ("2026-12-16T09:30:00Z", "2026-12-16T09:30:00.000Z"),
            ("2026-12-16T09:30:00.1234z", "2026-12-16T09:30:00.123Z"),
            ("2026-12-16T10:30:00+01:00", "2026-12-16T09:30:00.000Z"),
            ("2026-12-16T00:15:00-02:30", "2026-12-16T02:45:00.000Z"),
            // Before 1970: as early as any stored time can be, or after it.
            ("0089-09-11T12:19:15.0Z", "1970-01-01T00:00:00.000Z"),
            ("1969-12-31T23:00:00-05:00", "1970-01-01T04:00:00.000Z"),
            ("1600-02-29T00:00:00Z", "1970-01-01T00:00:00.000Z"),
        ] {
            assert_eq!(parse_time(text).as_deref(), Some(stored), "{text}");
        }
        for bad in [
            "",
            "yesterday",
            "2026-12-16",
            "2026-12-16T09:30:00",
            "2026-12-16T09:30:00+25:00",
            "1700-02-29T00:00:00Z",
        ] {
            assert_eq!(parse_time(bad), None, "{bad}");
        }
    }
}
