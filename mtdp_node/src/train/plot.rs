//! The loss curve as a PNG (log-scale loss against step), drawn without fonts so that it
//! needs no system libraries: training loss in blue, validation loss in red.

use std::path::Path;

use plotters::prelude::*;

use crate::{Error, Result};

/// Draws `train` and `val` (step, loss) series into `path`.
pub fn loss_curve(path: &Path, train: &[(u64, f64)], val: &[(u64, f64)]) -> Result<()> {
    let pts: Vec<&(u64, f64)> = train
        .iter()
        .chain(val)
        .filter(|(_, l)| l.is_finite() && *l > 0.0)
        .collect();
    if pts.is_empty() {
        return Ok(());
    }
    let max_step = pts.iter().map(|p| p.0).max().unwrap_or(1).max(1) as f64;
    let (lo, hi) = pts
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.1.ln()), b.max(p.1.ln()))
        });
    let span = (hi - lo).max(1e-6);
    let (w, h) = (800i32, 480i32);
    let (ml, mr, mt, mb) = (40i32, 20i32, 20i32, 40i32);
    let map = |s: u64, l: f64| -> (i32, i32) {
        let x = ml + ((s as f64 / max_step) * (w - ml - mr) as f64) as i32;
        let y = mt + (((hi - l.ln()) / span) * (h - mt - mb) as f64) as i32;
        (x, y)
    };
    let err = |e: String| Error::Io {
        path: path.into(),
        source: std::io::Error::other(e),
    };
    let root = BitMapBackend::new(path, (w as u32, h as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let axis = ShapeStyle::from(&BLACK).stroke_width(1);
    root.draw(&PathElement::new(
        vec![(ml, mt), (ml, h - mb), (w - mr, h - mb)],
        axis,
    ))
    .map_err(|e| err(e.to_string()))?;
    // decade ticks on the loss axis
    let mut d = lo.exp().log10().floor();
    while d <= hi.exp().log10().ceil() {
        let l = 10f64.powf(d);
        if l.ln() >= lo && l.ln() <= hi {
            let (_, y) = map(0, l);
            root.draw(&PathElement::new(
                vec![(ml - 6, y), (w - mr, y)],
                ShapeStyle::from(&RGBColor(220, 220, 220)),
            ))
            .map_err(|e| err(e.to_string()))?;
        }
        d += 1.0;
    }
    let line = |series: &[(u64, f64)]| -> Vec<(i32, i32)> {
        series
            .iter()
            .filter(|(_, l)| l.is_finite() && *l > 0.0)
            .map(|&(s, l)| map(s, l))
            .collect()
    };
    root.draw(&PathElement::new(
        line(train),
        ShapeStyle::from(&BLUE).stroke_width(1),
    ))
    .map_err(|e| err(e.to_string()))?;
    if !val.is_empty() {
        root.draw(&PathElement::new(
            line(val),
            ShapeStyle::from(&RED).stroke_width(2),
        ))
        .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// (step, loss) points.
pub type Series = Vec<(u64, f64)>;

/// The (train, validation) loss series of a run's `train_log.csv`.
pub fn read_log(path: &Path) -> Result<(Series, Series)> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io {
        path: path.into(),
        source: e,
    })?;
    let (mut train, mut val) = (vec![], vec![]);
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let Some(step) = f.first().and_then(|s| s.parse().ok()) else {
            continue;
        };
        if let Some(l) = f.get(2).and_then(|s| s.parse().ok()) {
            train.push((step, l));
        }
        if let Some(v) = f.get(6).and_then(|s| s.parse().ok()) {
            val.push((step, v));
        }
    }
    Ok((train, val))
}

/// Colors of the runs compared in one panel: blue, red, green, purple.
const RUN_COLORS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];

/// Panels side by side, each comparing runs (train, val) on one log-loss axis: run `i` in
/// color `i` (blue, red, green, purple), training loss thin and faded, validation loss thick
/// (each later run narrower, drawn on top).
pub fn compare_curves(path: &Path, panels: &[Vec<(Series, Series)>]) -> Result<()> {
    let (pw, h) = (640i32, 480i32);
    let w = pw * panels.len().max(1) as i32;
    let err = |e: String| Error::Io {
        path: path.into(),
        source: std::io::Error::other(e),
    };
    let root = BitMapBackend::new(path, (w as u32, h as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    for (pi, runs) in panels.iter().enumerate() {
        let x0 = pi as i32 * pw;
        let pts: Vec<&(u64, f64)> = runs
            .iter()
            .flat_map(|(t, v)| t.iter().chain(v))
            .filter(|(_, l)| l.is_finite() && *l > 0.0)
            .collect();
        if pts.is_empty() {
            continue;
        }
        let max_step = pts.iter().map(|p| p.0).max().unwrap_or(1).max(1) as f64;
        let (lo, hi) = pts
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p.1.ln()), b.max(p.1.ln()))
            });
        let span = (hi - lo).max(1e-6);
        let (ml, mr, mt, mb) = (40i32, 20i32, 20i32, 40i32);
        let map = |s: u64, l: f64| -> (i32, i32) {
            let x = x0 + ml + ((s as f64 / max_step) * (pw - ml - mr) as f64) as i32;
            let y = mt + (((hi - l.ln()) / span) * (h - mt - mb) as f64) as i32;
            (x, y)
        };
        root.draw(&PathElement::new(
            vec![(x0 + ml, mt), (x0 + ml, h - mb), (x0 + pw - mr, h - mb)],
            ShapeStyle::from(&BLACK).stroke_width(1),
        ))
        .map_err(|e| err(e.to_string()))?;
        // ticks at 1, 2 and 5 times each decade of the loss axis
        let mut d = lo.exp().log10().floor();
        while d <= hi.exp().log10().ceil() {
            for m in [1.0, 2.0, 5.0] {
                let l = m * 10f64.powf(d);
                if l.ln() >= lo && l.ln() <= hi {
                    let (_, y) = map(0, l);
                    let grey = if m == 1.0 { 200 } else { 235 };
                    root.draw(&PathElement::new(
                        vec![(x0 + ml - 6, y), (x0 + pw - mr, y)],
                        ShapeStyle::from(&RGBColor(grey, grey, grey)),
                    ))
                    .map_err(|e| err(e.to_string()))?;
                }
            }
            d += 1.0;
        }
        for (ri, (train, val)) in runs.iter().enumerate() {
            let c = RUN_COLORS[ri % RUN_COLORS.len()];
            let line = |series: &[(u64, f64)]| -> Vec<(i32, i32)> {
                series
                    .iter()
                    .filter(|(_, l)| l.is_finite() && *l > 0.0)
                    .map(|&(s, l)| map(s, l))
                    .collect()
            };
            root.draw(&PathElement::new(
                line(train),
                ShapeStyle::from(&c.mix(0.35)).stroke_width(1),
            ))
            .map_err(|e| err(e.to_string()))?;
            // later runs drawn narrower on top, so that equal curves stay visible
            let width = 6u32.saturating_sub(2 * ri as u32).max(2);
            root.draw(&PathElement::new(
                line(val),
                ShapeStyle::from(&c).stroke_width(width),
            ))
            .map_err(|e| err(e.to_string()))?;
            for &(s, l) in val.iter().filter(|(_, l)| l.is_finite() && *l > 0.0) {
                root.draw(&Circle::new(
                    map(s, l),
                    width as i32 + 2,
                    ShapeStyle::from(&c).filled(),
                ))
                .map_err(|e| err(e.to_string()))?;
            }
        }
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}
