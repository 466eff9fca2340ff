//! `train.log` of a run folder: what was loaded, resumed, validated, saved and why it stopped,
//! one timestamped line each (also logged through tracing).

use anyhow::Result;
use std::io::Write;
use std::path::Path;

pub const RUN_LOG_FILE: &str = "train.log";

pub struct RunLog {
    /// `None` on data-parallel ranks other than 0, which only log at debug level.
    file: Option<std::fs::File>,
}

impl RunLog {
    pub fn open(run_dir: &Path) -> Result<Self> {
        Ok(Self {
            file: Some(super::run_dir::append(&run_dir.join(RUN_LOG_FILE))?),
        })
    }

    /// A log that writes no file (data-parallel ranks other than 0).
    pub fn silent() -> Self {
        Self { file: None }
    }

    pub fn info(&mut self, msg: &str) {
        let Some(file) = self.file.as_mut() else {
            tracing::debug!("{msg}");
            return;
        };
        tracing::info!("{msg}");
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let _ = writeln!(file, "{} UTC  {msg}", utc(now));
    }
}

/// UTC date and time of a Unix timestamp, `YYYY-MM-DD hh:mm:ss` (civil-from-days).
fn utc(secs: u64) -> String {
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    #[test]
    fn utc_dates() {
        assert_eq!(super::utc(0), "1970-01-01 00:00:00");
        assert_eq!(super::utc(951_782_400), "2000-02-29 00:00:00");
        assert_eq!(super::utc(1_796_980_000), "2026-12-11 09:06:40");
    }
}
