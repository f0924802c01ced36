//! Writes a freshly initialised lamp-s (fixed seed) to `model/checkpoints/lamp-s.bpk`, the
//! checkpoint built into the crate until a trained one replaces it.
//!
//! `cargo run -p lamp-model --example init_checkpoint [-- OUT.bpk]`

use burn::prelude::*;
use lamp_model::checkpoint::{fresh_lamp_s, model_id, save_file};
use lamp_model::config::ModelConfig;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args()
        .nth(1)
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| {
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/lamp-s.bpk")
        });
    let device = Device::flex();
    let model = fresh_lamp_s(&device, 2026);
    println!("lamp-s: {} parameters", model.num_params());
    save_file(model, &out)?;
    let bytes = std::fs::read(&out)?;
    println!(
        "wrote {} ({} bytes), id {}",
        out.display(),
        bytes.len(),
        model_id(&ModelConfig::lamp_s(), &bytes)
    );
    Ok(())
}
