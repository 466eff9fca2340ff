//! Masks for a set of images (`memseg predict`): the inputs a path names, read in chunks,
//! consecutive images of one size batched, and per image a colour mask, an overlay and a
//! class-id PNG.

use crate::inference::{Net, argmax_ids, probabilities_batch};
use crate::visual;
use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use memseg_data::io::{atomic_write, encode_png_gray, read_rgb, write_png_rgb};
use memseg_data::palette::Palette;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The images `input` names: an image, every PNG or JPEG of a folder (sorted), or the first
/// column of a list file (`.txt`, `.lst`: "image [label]" per line, relative to the list).
pub fn collect_inputs(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_dir() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(input)
            .with_context(|| format!("{}: cannot list folder", input.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension()
                    .is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_string_lossy().to_lowercase().as_str()))
            })
            .collect();
        v.sort();
        if v.is_empty() {
            bail!("{}: no PNG or JPEG images in folder", input.display());
        }
        Ok(v)
    } else if input.extension().is_some_and(|e| e == "txt" || e == "lst") {
        let text = std::fs::read_to_string(input).with_context(|| format!("{}: cannot read list", input.display()))?;
        let base = input.parent().unwrap_or(Path::new("."));
        Ok(text
            .lines()
            .filter_map(|l| l.split_whitespace().next())
            .map(|p| base.join(p))
            .collect())
    } else if input.exists() {
        Ok(vec![input.to_path_buf()])
    } else {
        bail!("{}: no such file or folder", input.display())
    }
}

/// How predicting a set of images went.
pub struct PredictTimes {
    pub images: usize,
    /// Wall time, reading and writing included.
    pub seconds: f64,
    /// Time in the network alone.
    pub network_seconds: f64,
}

/// What to predict and where the pictures go.
pub struct PredictJob<'a> {
    pub inputs: &'a [PathBuf],
    pub out: &'a Path,
    pub palette: &'a Palette,
    /// Images read at a time; runs of consecutive images of one size within a chunk form one
    /// batch.
    pub batch: usize,
    /// Average with the mirrored image.
    pub flip: bool,
}

/// Writes `<stem>_mask.png`, `<stem>_overlay.png` and `<stem>_ids.png` for every input,
/// calling `done` after each image.
pub fn predict_images(net: &Net, job: &PredictJob, device: &Device, mut done: impl FnMut()) -> Result<PredictTimes> {
    if job.batch == 0 {
        bail!("--batch must be at least 1");
    }
    let start = Instant::now();
    let mut network_seconds = 0.0;
    for chunk in job.inputs.chunks(job.batch) {
        let images: Vec<(PathBuf, image::RgbImage)> = chunk
            .iter()
            .map(|p| read_rgb(p).map(|img| (p.clone(), img)))
            .collect::<Result<_>>()?;
        let mut k = 0;
        while k < images.len() {
            let (w, h) = images[k].1.dimensions();
            let run = images[k..].iter().take_while(|(_, i)| i.dimensions() == (w, h)).count();
            let (w, h) = (w as usize, h as usize);
            let mut data = Vec::with_capacity(run * 3 * h * w);
            for (_, img) in &images[k..k + run] {
                data.extend(memseg_data::augment::normalize_rgb(img));
            }
            let t = Instant::now();
            let ids = match net {
                // The fast runtime's final upsampling is fused with the argmax.
                Net::Fast(f) if !job.flip => f.predict(&memseg_runtime::Feat::from_nchw(run, 3, h, w, &data)),
                _ => argmax_ids(probabilities_batch(net, data, run, h, w, job.flip, device)),
            };
            network_seconds += t.elapsed().as_secs_f64();
            for (n, (path, img)) in images[k..k + run].iter().enumerate() {
                write_outputs(job, path, img, &ids[n * h * w..(n + 1) * h * w], (w, h))?;
                done();
            }
            k += run;
        }
    }
    Ok(PredictTimes {
        images: job.inputs.len(),
        seconds: start.elapsed().as_secs_f64(),
        network_seconds,
    })
}

fn write_outputs(
    job: &PredictJob,
    path: &Path,
    img: &image::RgbImage,
    ids: &[u8],
    (w, h): (usize, usize),
) -> Result<()> {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "image".into());
    let mask = visual::color_mask(ids, w, h, job.palette);
    write_png_rgb(&job.out.join(format!("{stem}_mask.png")), &mask)?;
    write_png_rgb(
        &job.out.join(format!("{stem}_overlay.png")),
        &visual::overlay(img, &mask, 0.5),
    )?;
    atomic_write(
        &job.out.join(format!("{stem}_ids.png")),
        &encode_png_gray(w as u32, h as u32, ids)?,
    )
}
