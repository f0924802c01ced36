//! Compares two data sets through lamp-sim's reader: the same scenarios (ids, files
//! relative to the root, splits, map ids, logs), and every scenario reads back with the
//! same header, tracks, categories and states (floats compared bit for bit). Files need
//! not be byte-identical (compression and encoding may differ). Maps and manifests, when
//! present, must be byte-identical.
//!
//! ```text
//! cargo run -p lamp-sim --example compare_datasets -- REFERENCE_DIR OTHER_DIR
//! ```

use std::path::{Path, PathBuf};

use anyhow::{Context, bail, ensure};
use lamp_sim::{Dataset, DatasetEntry, MANIFEST_FILE, Scenario};

fn relative(root: &Path, p: &Path) -> PathBuf {
    p.strip_prefix(root).unwrap_or(p).to_path_buf()
}

/// Floats bit for bit, the rest with `==`.
fn same_scenario(a: &Scenario, b: &Scenario) -> Result<(), String> {
    let header = |s: &Scenario| {
        (
            s.scenario_id.clone(),
            s.city.clone(),
            s.focal_track_id.clone(),
            s.start_timestamp,
            s.end_timestamp,
            s.num_timestamps,
            s.map_id,
            s.slice_id.clone(),
            s.tracks.len(),
        )
    };
    if header(a) != header(b) {
        return Err(format!("header {:?} != {:?}", header(a), header(b)));
    }
    for (ta, tb) in a.tracks.iter().zip(&b.tracks) {
        if (&ta.track_id, ta.object_type, ta.category)
            != (&tb.track_id, tb.object_type, tb.category)
            || ta.object_states.len() != tb.object_states.len()
        {
            return Err(format!("track {} differs", ta.track_id));
        }
        for (sa, sb) in ta.object_states.iter().zip(&tb.object_states) {
            let bits = |s: &lamp_sim::ObjectState| {
                (
                    s.observed,
                    s.timestep,
                    s.position[0].to_bits(),
                    s.position[1].to_bits(),
                    s.heading.to_bits(),
                    s.velocity[0].to_bits(),
                    s.velocity[1].to_bits(),
                )
            };
            if bits(sa) != bits(sb) {
                return Err(format!(
                    "track {} step {}: {sa:?} != {sb:?}",
                    ta.track_id, sa.timestep
                ));
            }
        }
    }
    if a != b {
        return Err("scenarios differ".into());
    }
    Ok(())
}

fn key(root: &Path, e: &DatasetEntry) -> impl PartialEq + std::fmt::Debug {
    (
        e.scenario_id.clone(),
        relative(root, &e.scenario_path),
        relative(root, &e.map_path),
        e.split,
        e.map_id,
        e.log_id.clone(),
    )
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [a, b] = args.as_slice() else {
        bail!("usage: compare_datasets REFERENCE_DIR OTHER_DIR");
    };
    let (a, b) = (Path::new(a), Path::new(b));
    let da = Dataset::open(a).with_context(|| format!("opening {}", a.display()))?;
    let db = Dataset::open(b).with_context(|| format!("opening {}", b.display()))?;
    ensure!(
        da.len() == db.len(),
        "{} scenarios vs {}",
        da.len(),
        db.len()
    );
    for (ea, eb) in da.entries().iter().zip(db.entries()) {
        ensure!(
            key(da.root(), ea) == key(db.root(), eb),
            "entries differ: {:?} vs {:?}",
            key(da.root(), ea),
            key(db.root(), eb)
        );
    }
    for (i, (la, lb)) in da.iter().zip(db.iter()).enumerate() {
        let (la, lb) = (la?, lb?);
        if let Err(e) = same_scenario(&la.scenario, &lb.scenario) {
            bail!("scenario {i} ({}): {e}", la.entry.scenario_id);
        }
    }
    let mut extra = vec![PathBuf::from(MANIFEST_FILE)];
    if let Some(m) = da.manifest() {
        extra.extend(m.maps.iter().map(|m| PathBuf::from(&m.file)));
    }
    for f in &extra {
        let (fa, fb) = (da.root().join(f), db.root().join(f));
        if fa.is_file() || fb.is_file() {
            let ba = std::fs::read(&fa).with_context(|| format!("reading {}", fa.display()))?;
            let bb = std::fs::read(&fb).with_context(|| format!("reading {}", fb.display()))?;
            ensure!(ba == bb, "{} differs", f.display());
        }
    }
    let rows: usize = da
        .iter()
        .map(|l| {
            l.map(|l| {
                l.scenario
                    .tracks
                    .iter()
                    .map(|t| t.object_states.len())
                    .sum::<usize>()
            })
        })
        .sum::<Result<usize, _>>()?;
    println!(
        "identical: {} scenarios ({rows} rows), manifest and {} map files",
        da.len(),
        extra.len() - 1
    );
    Ok(())
}
