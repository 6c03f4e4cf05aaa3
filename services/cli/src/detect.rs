//! `vservo detect`: LED candidates in an image, and with predictions
//! their association.

use anyhow::{Context, Result};
use vservo_sim::LED_COUNT;
use vservo_vision::{Detector, Matcher, Roi};

/// A predicted LED in a `--predict` file (ids as in the paper, G1 to G6).
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct PredictedLed {
    id: usize,
    x: f64,
    y: f64,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Predictions {
    leds: Vec<PredictedLed>,
}

fn read_rgb_png(path: &std::path::Path) -> Result<image::RgbImage> {
    let img = image::open(path)
        .with_context(|| format!("cannot read {} as a PNG image", path.display()))?;
    match img {
        image::DynamicImage::ImageRgb8(rgb) => Ok(rgb),
        other => anyhow::bail!(
            "{} is a {:?} image; vservo detect needs 8-bit RGB",
            path.display(),
            other.color()
        ),
    }
}

pub(crate) fn run(path: &std::path::Path, predict: Option<&std::path::Path>) -> Result<()> {
    let image = read_rgb_png(path)?;
    let predicted = predict
        .map(|p| -> Result<[Option<[f64; 2]>; LED_COUNT]> {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            let de = &mut serde_json::Deserializer::from_str(&text);
            let file: Predictions = serde_path_to_error::deserialize(de).map_err(|e| {
                anyhow::anyhow!("{}: field `{}`: {}", p.display(), e.path(), e.inner())
            })?;
            let mut out = [None; LED_COUNT];
            for (k, led) in file.leds.iter().enumerate() {
                anyhow::ensure!(
                    (1..=LED_COUNT).contains(&led.id),
                    "{}: leds[{k}].id must be 1 to 6, got {}",
                    p.display(),
                    led.id
                );
                anyhow::ensure!(
                    led.x.is_finite() && led.y.is_finite(),
                    "{}: leds[{k}] needs finite x and y",
                    p.display()
                );
                out[led.id - 1] = Some([led.x, led.y]);
            }
            Ok(out)
        })
        .transpose()?;
    let roi = predicted.and_then(|p| {
        Roi::around(
            p.iter().flatten().copied(),
            30.0,
            image.width(),
            image.height(),
        )
    });
    let mut found = Vec::new();
    Detector::default().detect(&image, roi, &mut found);
    let mut doc = serde_json::json!({ "candidates": found });
    if let Some(p) = predicted {
        let assoc: Vec<_> = Matcher::default()
            .associate(&p, &found)
            .into_iter()
            .map(|a| serde_json::json!({ "led": a.led + 1, "candidate": a.candidate }))
            .collect();
        doc["associations"] = assoc.into();
    }
    println!("{doc}");
    Ok(())
}

/// `vservo detect`'s arguments.
#[derive(clap::Args)]
pub(crate) struct DetectArgs {
    /// An 8-bit RGB PNG.
    pub(crate) image: std::path::PathBuf,
    /// Predicted LEDs: {"leds": [{"id": 1..6, "x", "y"}, ...]}.
    #[arg(long)]
    pub(crate) predict: Option<std::path::PathBuf>,
}

pub(crate) fn command(a: DetectArgs) -> anyhow::Result<()> {
    run(&a.image, a.predict.as_deref())
}
