//! The files of an evaluation report (`memseg eval`): scores, the confusion matrix, a per-class
//! table and two pictures.

use crate::metrics::{ConfusionMatrix, Scores};
use crate::visual;
use anyhow::Result;
use memseg_data::io::{atomic_write, write_png_rgb};
use std::path::Path;

/// Writes `scores.json`, `confusion.json`, `per_class.md`, `confusion.png` and
/// `per_class_iou.png` into `out`, each atomically.
pub fn write_eval_report(
    out: &Path,
    scores: &Scores,
    cm: &ConfusionMatrix,
    class_names: &[String],
    class_colors: &[[u8; 3]],
) -> Result<()> {
    atomic_write(
        &out.join("scores.json"),
        serde_json::to_string_pretty(scores)?.as_bytes(),
    )?;
    atomic_write(&out.join("confusion.json"), serde_json::to_string(cm)?.as_bytes())?;
    let table: String = class_names
        .iter()
        .enumerate()
        .map(|(i, n)| format!("{i}: {n}\n"))
        .collect();
    atomic_write(
        &out.join("per_class.md"),
        format!("{}\nClass indices in the pictures:\n\n{table}", scores.class_table()).as_bytes(),
    )?;
    write_png_rgb(&out.join("confusion.png"), &visual::confusion_png(cm))?;
    write_png_rgb(
        &out.join("per_class_iou.png"),
        &visual::class_bars(&scores.per_class_iou, class_colors),
    )
}
