//! `lamp-sim stats`: motion statistics of one data set, or of two side by side, with a
//! plot of their distributions.

use std::path::{Path, PathBuf};

use anyhow::Context;
use lamp_sim::Dataset;
use lamp_sim::stats::{DatasetStats, Quantity, stats_markdown};
use plotters::prelude::*;

/// The font embedded for labels (DejaVu Sans, Bitstream Vera licence, see
/// `assets/fonts/DejaVuSans.LICENSE`).
static FONT: &[u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");

/// Arguments of `lamp-sim stats`.
#[derive(Debug, clap::Args)]
pub struct StatsArgs {
    /// A data set in the AV2 layout (or a LAMP synthetic set, or one scenario folder).
    #[arg(long)]
    pub data: PathBuf,
    /// A second data set, printed beside the first.
    #[arg(long)]
    pub against: Option<PathBuf>,
    /// Names of the two columns (default: the folders' names).
    #[arg(long, value_delimiter = ',')]
    pub names: Vec<String>,
    /// Read at most this many scenarios of each data set.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Draw the distributions (histograms, one panel per quantity) to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

fn open(path: &Path, limit: Option<usize>) -> anyhow::Result<DatasetStats> {
    let ds = Dataset::open(path).with_context(|| format!("opening {}", path.display()))?;
    anyhow::ensure!(!ds.is_empty(), "{} holds no scenario", path.display());
    DatasetStats::collect(&ds, limit).with_context(|| format!("reading {}", path.display()))
}

fn folder_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}

/// Runs `lamp-sim stats`.
pub fn run(args: StatsArgs) -> anyhow::Result<()> {
    let folders: Vec<&Path> = std::iter::once(args.data.as_path())
        .chain(args.against.as_deref())
        .collect();
    let mut stats = Vec::with_capacity(folders.len());
    for folder in &folders {
        stats.push(open(folder, args.limit)?);
    }
    let names: Vec<String> = folders
        .iter()
        .enumerate()
        .map(|(i, folder)| {
            args.names
                .get(i)
                .cloned()
                .unwrap_or_else(|| folder_name(folder))
        })
        .collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    print!("{}", stats_markdown(&names, &mut stats));
    if let Some(out) = &args.plot {
        plot(out, &names, &stats)?;
        println!("wrote {}", out.display());
    }
    Ok(())
}

/// Histograms of every quantity with samples, the data sets (one or two) overlaid (shares
/// of each one's samples per bin, so sets of different sizes compare).
fn plot(out: &Path, names: &[&str], stats: &[DatasetStats]) -> anyhow::Result<()> {
    let err = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing {}: {e}", out.display());
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow::anyhow!("the embedded font is not a valid TrueType font"))?;
    let quantities: Vec<Quantity> = Quantity::ALL
        .into_iter()
        .filter(|&q| stats.iter().any(|s| !s.samples(q).is_empty()))
        .collect();
    let cols = 4usize;
    let rows = quantities.len().div_ceil(cols).max(1);
    let root = BitMapBackend::new(out, (cols as u32 * 400, rows as u32 * 300)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let colours = [RGBColor(200, 60, 40), RGBColor(40, 90, 200)];
    for (area, &q) in root.split_evenly((rows, cols)).iter().zip(&quantities) {
        // The range: 0 (or the lowest 1st percentile) to the highest 99th percentile.
        let mut hi = 0.0f64;
        let mut lo = 0.0f64;
        for s in stats {
            let mut v = s.samples(q).to_vec();
            if v.is_empty() {
                continue;
            }
            v.sort_by(f64::total_cmp);
            hi = hi.max(v[(v.len() - 1) * 99 / 100]);
            lo = lo.min(v[(v.len() - 1) / 100]);
        }
        if hi <= lo {
            hi = lo + 1.0;
        }
        const BINS: usize = 30;
        let width = (hi - lo) / BINS as f64;
        let hist = |s: &DatasetStats| -> Vec<f64> {
            let v = s.samples(q);
            let mut h = vec![0.0; BINS];
            for &x in v {
                let i = (((x - lo) / width).floor().max(0.0) as usize).min(BINS - 1);
                h[i] += 1.0;
            }
            let n = v.len().max(1) as f64;
            h.iter().map(|c| c / n).collect()
        };
        let hs: Vec<Vec<f64>> = stats.iter().map(hist).collect();
        let top = hs.iter().flatten().copied().fold(0.0, f64::max).max(1e-3) * 1.1;
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{} ({})", q.name(), q.unit()), ("sans-serif", 16))
            .margin(6)
            .x_label_area_size(22)
            .y_label_area_size(36)
            .build_cartesian_2d(lo..hi, 0.0..top)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_labels(5)
            .y_labels(4)
            .label_style(("sans-serif", 11))
            .draw()
            .map_err(err)?;
        for (((h, s), &name), &colour) in
            hs.iter().zip(stats).zip(names).zip(colours.iter().cycle())
        {
            if s.samples(q).is_empty() {
                continue;
            }
            let pts: Vec<(f64, f64)> = h
                .iter()
                .enumerate()
                .flat_map(|(i, &y)| {
                    let x0 = lo + i as f64 * width;
                    [(x0, y), (x0 + width, y)]
                })
                .collect();
            chart
                .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
                .map_err(err)?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 11))
            .background_style(WHITE.mix(0.8))
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}
