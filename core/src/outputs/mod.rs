//! Stage outputs as typed contracts: every file that one stage writes and another reads has its
//! row or document type here, with exactly one writer and one reader.
//!
//! | file | written by | read by | type |
//! | --- | --- | --- | --- |
//! | `alignment/<r>__<q>/correspondences/index.csv` | align | train, reproduce | [`alignment::CorrespondenceRow`] |
//! | `alignment/<r>__<q>/poses.csv` | align | tests, users | [`alignment::PoseRow`] |
//! | `OUT/poses.csv` (generic drives) | align | tests, users | [`alignment::GenericPoseRow`] |
//! | `alignment/<r>__<q>/errors.json` | align | reproduce | [`alignment::ErrorReport`] |
//! | `<run>/metrics.csv`, `<run>/validation.csv` | train | train (resume), reproduce | [`training::MetricsRow`], [`training::ValidationRow`] |
//! | `<eval>/<method>/results.csv` | track | track (resume), tests | [`evaluation::ResultRow`] |
//! | `<eval>/summary.json` | track | reproduce, users | [`evaluation::Summary`] |
//!
//! CSV files are plain comma-separated text with a header (the `csv` crate: a field holding a
//! comma or a quote is quoted), readable as they are by numpy, pandas and spreadsheets. A reader
//! names the file and the line of a bad row.

pub mod alignment;
pub mod evaluation;
pub mod table;
pub mod training;

/// Refuses an output folder that holds files but was not made by relockit (no `config.json` of
/// relockit's in it): a typo in `--out` or a user's own folder is never written into. A missing
/// or empty folder, or one of relockit's (`what`: e.g. "evaluation"), is fine.
pub fn check_own_folder(dir: &std::path::Path, what: &str) -> crate::Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(());
    };
    let mut names: Vec<String> = entries
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    if names.is_empty() {
        return Ok(());
    }
    let ours = |config: &std::path::Path| {
        std::fs::read(config)
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .is_some_and(|v| v["tool"]["name"] == "relockit")
    };
    // Sharded runs write their config into `shards/I-of-N/` of the folder (a shard that has just
    // started may not have written it yet: a `shards` folder of `I-of-N` folders only is ours).
    let shard_name = |n: &str| {
        n.split_once("-of-")
            .is_some_and(|(a, b)| a.parse::<usize>().is_ok() && b.parse::<usize>().is_ok())
    };
    let shards_ours = std::fs::read_dir(dir.join("shards")).is_ok_and(|rd| {
        rd.flatten()
            .all(|e| e.path().is_dir() && shard_name(&e.file_name().to_string_lossy()))
    });
    if ours(&dir.join("config.json")) || (shards_ours && names == ["shards"]) {
        return Ok(());
    }
    names.sort();
    let more = names.len() > 5;
    names.truncate(5);
    Err(crate::Error::format(
        dir,
        format!(
            "the folder is not empty and is not a relockit {what} (it holds {}{}): choose an empty or new --out",
            names.join(", "),
            if more { ", ..." } else { "" }
        ),
    ))
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_foreign_folder_is_refused_and_an_own_one_taken() {
        let dir = tempfile::tempdir().expect("tmp");
        let d = dir.path().join("out");
        super::check_own_folder(&d, "evaluation").expect("missing is fine");
        std::fs::create_dir(&d).expect("mkdir");
        super::check_own_folder(&d, "evaluation").expect("empty is fine");
        std::fs::write(d.join("config.json"), "notes").expect("write");
        let e = super::check_own_folder(&d, "evaluation").expect_err("foreign");
        assert!(e.to_string().contains("config.json"), "{e}");
        std::fs::write(d.join("config.json"), r#"{"tool": {"name": "relockit"}}"#).expect("write");
        super::check_own_folder(&d, "evaluation").expect("ours");
    }
}
