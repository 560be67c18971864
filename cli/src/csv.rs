//! The predictions CSV that `mp-infer --csv` and `mp-serve replay` write:
//! one row per predicted keyframe, `episode,step,phase,m00..m33` (the TCP
//! pose, row-major), what `../policy-dev`-style physics scorers read.

use std::io::Write;

use mp_library::pose::to_row_major;
use mp_library::predictions::PredictionRecord;

/// Writes the CSV beside its destination and renames it into place, so a
/// full disk or a crash leaves the old file or none, never a short one. A
/// destination that is not a regular file (a pipe, /dev/stdout) is written
/// in place; every write and the final flush are checked either way.
pub fn write_csv(path: &std::path::Path, rows: &[PredictionRecord]) -> anyhow::Result<()> {
    let in_place = path.exists() && !path.is_file();
    let tmp = if in_place {
        path.to_owned()
    } else {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        path.with_file_name(format!(".{name}.tmp"))
    };
    let result = (|| -> std::io::Result<()> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
        write!(f, "episode,step,phase")?;
        for r in 0..4 {
            for c in 0..4 {
                write!(f, ",m{r}{c}")?;
            }
        }
        writeln!(f)?;
        for r in rows {
            let Some(tcp) = &r.tcp else { continue };
            write!(f, "{},{},{}", r.episode, r.step, r.phase)?;
            for v in to_row_major(tcp) {
                write!(f, ",{v}")?;
            }
            writeln!(f)?;
        }
        let f = f.into_inner().map_err(|e| e.into_error())?;
        if !in_place {
            f.sync_all()?;
        }
        Ok(())
    })();
    if let Err(e) = result {
        if !in_place {
            let _ = std::fs::remove_file(&tmp);
        }
        return Err(e.into());
    }
    if !in_place {
        std::fs::rename(&tmp, path)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use mp_library::predictions::PredictionRecord;

    fn row() -> PredictionRecord {
        PredictionRecord {
            episode: "e.mcap".into(),
            task: "t".into(),
            step: 1,
            phase: mp_library::Phase::Pick,
            key: "k".into(),
            tcp: Some(mp_library::Pose::identity()),
            fitness: 1.0,
            demo: "d".into(),
            expert: None,
            message: None,
            object_instance: None,
            placement_instance: None,
            choice_margin: None,
            candidates: Vec::new(),
        }
    }

    #[test]
    fn a_full_disk_is_an_error_not_an_empty_file() {
        // Two rows fit the write buffer: only its last flush meets the
        // full disk, the flush a dropped BufWriter would swallow.
        if std::path::Path::new("/dev/full").exists() {
            assert!(write_csv(std::path::Path::new("/dev/full"), &[row(), row()]).is_err());
        }
        let rows = vec![row(); 2000];
        let dir = std::env::temp_dir().join(format!("mp-infer-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.csv");
        write_csv(&path, &rows).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.lines().count(), 2001);
        assert!(!dir.join(".p.csv.tmp").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
