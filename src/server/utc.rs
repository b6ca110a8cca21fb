//! Times for the outside world: Unix seconds as ISO 8601 UTC (GeoJSON `coordTimes`, GPX
//! `<time>`) and as GPS week and milliseconds of the week (MAVLink `GPS_INPUT`).
//!
//! GPS time does not have leap seconds: it ran 0 s ahead of UTC at its epoch (1980-01-06) and is
//! 18 s ahead since 2017-01-01. The table below lists the 18 leap seconds in between; a leap
//! second announced later must be added to it (none has been announced at the time of writing).

/// Days since 1970-01-01 of the civil date `y`-`m`-`d` (proleptic Gregorian; `m` 1…12).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12; // March = 0
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The civil date (y, m, d) of day `z` since 1970-01-01.
fn civil_from_days(z: i64) -> (i64, i64, i64) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// `t` (Unix seconds) as ISO 8601 UTC with milliseconds, e.g. `2025-12-13T10:00:00.100Z`.
pub(super) fn iso8601(t: f64) -> String {
    let ms = (t * 1000.0).round() as i64;
    let (secs, ms) = (ms.div_euclid(1000), ms.rem_euclid(1000));
    let (days, sod) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let (y, m, d) = civil_from_days(days);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{ms:03}Z", sod / 3600, sod / 60 % 60, sod % 60)
}

/// The UTC dates after whose last second a leap second was inserted, 1981…2016.
const LEAPS: [(i64, i64, i64); 18] = [
    (1981, 7, 1),
    (1982, 7, 1),
    (1983, 7, 1),
    (1985, 7, 1),
    (1988, 1, 1),
    (1990, 1, 1),
    (1991, 1, 1),
    (1992, 7, 1),
    (1993, 7, 1),
    (1994, 7, 1),
    (1996, 1, 1),
    (1997, 7, 1),
    (1999, 1, 1),
    (2006, 1, 1),
    (2009, 1, 1),
    (2012, 7, 1),
    (2015, 7, 1),
    (2017, 1, 1),
];

/// GPS − UTC (s) at Unix time `t`.
pub(super) fn gps_minus_utc(t: f64) -> i64 {
    LEAPS.iter().filter(|&&(y, m, d)| t >= (days_from_civil(y, m, d) * 86_400) as f64).count() as i64
}

/// GPS week number and milliseconds of the week of Unix time `t` (`None` before the GPS epoch).
pub(super) fn gps_week_ms(t: f64) -> Option<(u16, u32)> {
    let epoch = days_from_civil(1980, 1, 6) * 86_400;
    let gps = t - epoch as f64 + gps_minus_utc(t) as f64;
    if gps.is_nan() || gps < 0.0 {
        return None;
    }
    let ms = (gps * 1000.0).round() as i64;
    const WEEK_MS: i64 = 604_800_000;
    Some((u16::try_from(ms / WEEK_MS).ok()?, (ms % WEEK_MS) as u32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iso_dates() {
        assert_eq!(iso8601(0.0), "1970-01-01T00:00:00.000Z");
        assert_eq!(iso8601(951_782_400.25), "2000-02-29T00:00:00.250Z");
        assert_eq!(iso8601(1_765_620_000.1), "2025-12-13T10:00:00.100Z");
        assert_eq!(iso8601(-0.5), "1969-12-31T23:59:59.500Z");
        for days in [-1000, 0, 11_016, 20_000, 100_000] {
            let (y, m, d) = civil_from_days(days);
            assert_eq!(days_from_civil(y, m, d), days);
        }
    }

    /// GPS epoch 1980-01-06 00:00:00 UTC is week 0, 0 ms; 2017-01-01 starts GPS − UTC = 18 s.
    /// Reference: 2025-12-13 10:00:00 UTC is GPS week 2396 (from Sunday 2025-12-07), Saturday:
    /// 6 days 10 h + 18 s = 554 418 s of the week.
    #[test]
    fn gps_week_and_ms() {
        assert_eq!(gps_week_ms(315_964_800.0), Some((0, 0)));
        assert_eq!(gps_minus_utc(1_483_228_799.0), 17);
        assert_eq!(gps_minus_utc(1_483_228_800.0), 18);
        assert_eq!(gps_week_ms(1_765_620_000.0), Some((2396, 554_418_000)));
        assert_eq!(gps_week_ms(1_765_620_000.123), Some((2396, 554_418_123)));
        assert_eq!(gps_week_ms(0.0), None);
    }
}
