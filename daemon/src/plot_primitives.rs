//! `lampd plot primitives --model FILE --out FILE.png`: the K decoded motion primitives of
//! a model's codebook (LAMP) or its K endpoint intentions (MTR-style, straight lines), in
//! the agent frame (x forward, y left), all from the origin, one colour each, with a 10 m
//! grid. No text is drawn (no font is needed).

use std::path::PathBuf;

use anyhow::Context;
use burn::prelude::*;
use plotters::prelude::*;

use lamp_model::checkpoint;
use lamp_model::config::ModelConfig;
use lamp_model::features::POSITION_SCALE;
use lamp_model::model::LampModel;
use lamp_shared::limits::FUTURE_STEPS;

/// Arguments of `lampd plot primitives`.
#[derive(Debug, clap::Args)]
pub struct PlotPrimitivesArgs {
    /// Checkpoint (`.bpk`); the built-in lamp-s checkpoint without it.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Model config (TOML) of the checkpoint; lamp-s without it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Image width and height in pixels.
    #[arg(long, default_value_t = 900)]
    pub size: u32,
}

/// The K primitives (or intention paths) of `model`, metres, agent frame.
pub fn primitive_paths(model: &LampModel) -> anyhow::Result<Vec<Vec<(f32, f32)>>> {
    let (_, paths) = model.intention_queries();
    let [k, t, _] = paths.dims();
    let values = paths
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("reading the primitives: {e:?}"))?;
    Ok((0..k)
        .map(|i| {
            std::iter::once((0.0, 0.0))
                .chain((0..t).map(|s| {
                    let at = (i * t + s) * 2;
                    (values[at] / POSITION_SCALE, values[at + 1] / POSITION_SCALE)
                }))
                .collect()
        })
        .collect())
}

/// Draws `paths` (metres, agent frame) to a PNG of `size` pixels.
pub fn draw(paths: &[Vec<(f32, f32)>], out: &std::path::Path, size: u32) -> anyhow::Result<()> {
    let pts = || paths.iter().flatten();
    let max_x = pts().map(|p| p.0).fold(10.0f32, f32::max);
    let min_x = pts().map(|p| p.0).fold(-10.0f32, f32::min);
    let max_abs_y = pts().map(|p| p.1.abs()).fold(10.0f32, f32::max);
    // Square metres: the wider of the two spans, with a margin.
    let span = (max_x - min_x).max(2.0 * max_abs_y) * 1.08;
    let cx = (max_x + min_x) / 2.0;
    let (x0, x1) = (cx - span / 2.0, cx + span / 2.0);
    let (y0, y1) = (-span / 2.0, span / 2.0);
    let root = BitMapBackend::new(out, (size, size)).into_drawing_area();
    root.fill(&WHITE)?;
    // Forward (x) points up the image, left (y) to the image's left.
    let mut chart = ChartBuilder::on(&root)
        .margin(10)
        .build_cartesian_2d(-y1..-y0, x0..x1)?;
    let grid = RGBColor(225, 225, 225);
    let step = 10.0f32;
    let mut g = (x0 / step).floor() * step;
    while g <= x1 {
        chart.draw_series(LineSeries::new([(-y1, g), (-y0, g)], &grid))?;
        g += step;
    }
    let mut g = (y0 / step).floor() * step;
    while g <= y1 {
        chart.draw_series(LineSeries::new([(g, x0), (g, x1)], &grid))?;
        g += step;
    }
    let k = paths.len().max(1);
    for (i, path) in paths.iter().enumerate() {
        let colour = HSLColor(i as f64 / k as f64, 0.75, 0.45);
        chart.draw_series(LineSeries::new(
            path.iter().map(|&(x, y)| (-y, x)),
            colour.stroke_width(2),
        ))?;
        if let Some(&(x, y)) = path.last() {
            chart.draw_series(std::iter::once(Circle::new((-y, x), 3, colour.filled())))?;
        }
    }
    chart.draw_series(std::iter::once(Circle::new((0.0, 0.0), 5, BLACK.filled())))?;
    root.present()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// Runs `lampd plot primitives`.
pub fn run(args: PlotPrimitivesArgs) -> anyhow::Result<()> {
    let device = Device::flex();
    let config = match &args.config {
        Some(p) => ModelConfig::from_file(p)?,
        None => ModelConfig::lamp_s(),
    };
    let model = match &args.model {
        Some(p) => checkpoint::load_file(&config, p, &device)?.0,
        None => checkpoint::default_model(&device)?.0,
    };
    let paths = primitive_paths(&model)?;
    debug_assert!(paths.iter().all(|p| p.len() == FUTURE_STEPS + 1));
    draw(&paths, &args.out, args.size)?;
    println!("{} primitives drawn to {}", paths.len(), args.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_the_k_primitives_of_the_default_model() {
        let device = Device::flex();
        let (model, _) = checkpoint::default_model(&device).unwrap();
        let paths = primitive_paths(&model).unwrap();
        assert_eq!(paths.len(), model.config.k);
        assert!(
            paths
                .iter()
                .all(|p| p.len() == FUTURE_STEPS + 1 && p[0] == (0.0, 0.0))
        );
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("p.png");
        draw(&paths, &out, 200).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
}
