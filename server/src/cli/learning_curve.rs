//! `ofvl learning-curve`: a base model's learning curve (the CSV that `train-base` appends at
//! every checkpoint) as a Markdown table and an SVG plot. `train-base --docs DIR` writes both
//! at every checkpoint; this command renders them again from a CSV.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

/// Render a learning-curve CSV as DIR/learning-curve.md (table) and DIR/learning-curve.svg.
#[derive(clap::Args)]
pub struct LearningCurveArgs {
    /// The CSV (MODEL/learning-curve.csv).
    csv: PathBuf,
    /// Folder to write learning-curve.md and learning-curve.svg into.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: &LearningCurveArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.csv)
        .with_context(|| format!("reading {}", args.csv.display()))?;
    write(&text, &args.out).with_context(|| format!("{}", args.csv.display()))?;
    println!("wrote learning-curve.md and learning-curve.svg to {}", args.out.display());
    Ok(())
}

/// One CSV row.
#[derive(Debug)]
struct Row {
    step: f64,
    seconds: f64,
    lr: f64,
    train_error: f64,
    test_error: f64,
    test_share: f64,
    shared: f64,
}

/// Writes the table and the plot of the CSV `text` into `dir`.
pub fn write(text: &str, dir: &Path) -> anyhow::Result<()> {
    let rows = parse(text)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let write = |name: &str, contents: String| {
        let path = dir.join(name);
        std::fs::write(&path, contents).with_context(|| format!("writing {}", path.display()))
    };
    write("learning-curve.md", table(&rows))?;
    write("learning-curve.svg", plot(&rows))
}

/// The first line of a learning-curve CSV, as `ofvl train-base` writes it.
pub const HEADER: &str =
    "step,train_seconds,lr,train_cell_error_m,test_cell_error_m,test_5cm5deg,shared_layers";

/// Rows recorded since the one with the lowest test cell error in the CSV `text` (0 when the
/// last row is the best; a tie is no improvement): how long training has stopped improving.
pub fn checkpoints_since_best(text: &str) -> anyhow::Result<usize> {
    let rows = parse(text)?;
    let best = rows
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.test_error.total_cmp(&b.1.test_error))
        .map_or(0, |(i, _)| i);
    Ok(rows.len().saturating_sub(best + 1))
}

fn parse(text: &str) -> anyhow::Result<Vec<Row>> {
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let header = lines.next().context("the CSV is empty")?;
    if !header.starts_with("step,train_seconds") {
        bail!("not a learning curve (header {header:?})");
    }
    lines
        .enumerate()
        .map(|(i, line)| {
            let v: Vec<f64> = line
                .split(',')
                .map(|f| f.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .with_context(|| format!("line {}: {line:?}", i + 2))?;
            if v.len() != 7 {
                bail!("line {}: {} fields, expected 7", i + 2, v.len());
            }
            Ok(Row {
                step: v[0],
                seconds: v[1],
                lr: v[2],
                train_error: v[3],
                test_error: v[4],
                test_share: v[5],
                shared: v[6],
            })
        })
        .collect()
}

fn table(rows: &[Row]) -> String {
    let mut out = String::from(
        "# Learning curve\n\nWritten by `ofvl train-base` at every checkpoint (or `ofvl \
         learning-curve CSV --out DIR`). Cell errors are medians in metres: training over \
         the steps since the last checkpoint, test on a few test frames of every room; \
         5cm/5deg is the share of those test frames localized that well.\n\n\
         ![learning curve](learning-curve.svg)\n\n\
         | step | training time | lr | train cell error | test cell error | test 5cm/5deg | \
         shared layers |\n|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let _ = writeln!(
            out,
            "| {} | {:.1} min | {:.2e} | {:.3} m | {:.3} m | {:.1} % | {:.0} % |",
            r.step,
            r.seconds / 60.0,
            r.lr,
            r.train_error,
            r.test_error,
            100.0 * r.test_share,
            100.0 * r.shared
        );
    }
    out
}

/// Cell errors (left axis, metres) and the 5cm/5deg share (right axis) against training time.
fn plot(rows: &[Row]) -> String {
    let (width, height, left, right, top, bottom) = (640.0, 360.0, 60.0, 60.0, 20.0, 40.0);
    let x_max = rows.iter().map(|r| r.seconds / 60.0).fold(1e-9, f64::max);
    let e_max = rows.iter().map(|r| r.train_error.max(r.test_error)).fold(1e-9, f64::max) * 1.1;
    let x = |minutes: f64| left + minutes / x_max * (width - left - right);
    let y = |fraction: f64| height - bottom - fraction * (height - top - bottom);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{width}\" height=\"{height}\" \
         font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" \
         fill=\"white\"/>\n"
    );
    let axis = format!("M{left},{top} V{} H{}", height - bottom, width - right);
    let _ = writeln!(svg, "<path d=\"{axis}\" stroke=\"black\" fill=\"none\"/>");
    let _ = writeln!(
        svg,
        "<path d=\"M{},{top} V{}\" stroke=\"black\"/>",
        width - right,
        height - bottom
    );
    for i in 0..=4 {
        let f = f64::from(i) / 4.0;
        let _ = writeln!(
            svg,
            "<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{:.2} m</text>\
             <text x=\"{}\" y=\"{}\">{:.0} %</text>\
             <text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{:.0}</text>",
            left - 4.0,
            y(f) + 4.0,
            f * e_max,
            width - right + 4.0,
            y(f) + 4.0,
            100.0 * f,
            x(f * x_max),
            height - bottom + 16.0,
            f * x_max
        );
    }
    let _ = writeln!(
        svg,
        "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">training time (minutes)</text>",
        (left + width - right) / 2.0,
        height - 6.0
    );
    // Each series as fractions of its axis.
    let series: [(&str, &str, Vec<f64>); 3] = [
        ("train cell error", "#1f77b4", rows.iter().map(|r| r.train_error / e_max).collect()),
        ("test cell error", "#ff7f0e", rows.iter().map(|r| r.test_error / e_max).collect()),
        ("test 5cm/5deg (right axis)", "#2ca02c", rows.iter().map(|r| r.test_share).collect()),
    ];
    for (i, (name, colour, values)) in series.iter().enumerate() {
        let points: Vec<String> = rows
            .iter()
            .zip(values)
            .map(|(r, &v)| format!("{:.1},{:.1}", x(r.seconds / 60.0), y(v)))
            .collect();
        let _ = writeln!(
            svg,
            "<polyline points=\"{}\" fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\"/>\
             <text x=\"{}\" y=\"{}\" fill=\"{colour}\">{name}</text>",
            points.join(" "),
            left + 10.0,
            top + 14.0 * (i as f64 + 1.0)
        );
    }
    svg.push_str("</svg>\n");
    svg
}

#[cfg(test)]
mod tests {
    use super::*;

    const CSV: &str = "step,train_seconds,lr,train_cell_error_m,test_cell_error_m,test_5cm5deg,\
                       shared_layers\n500,303,1.379e-3,1.4310,1.2635,0.0000,0.769\n\
                       750,582,1.330e-3,1.2915,1.2408,0.2500,0.769\n";

    #[test]
    fn renders_every_row() {
        let rows = parse(CSV).unwrap();
        assert_eq!(rows.len(), 2);
        let table = table(&rows);
        assert!(table.contains("| 750 | 9.7 min | 1.33e-3 | 1.292 m | 1.241 m | 25.0 % | 77 % |"));
        let svg = plot(&rows);
        assert_eq!(svg.matches("<polyline").count(), 3);
    }

    #[test]
    fn patience_counts_checkpoints_since_the_best_test_error() {
        let curve = |errors: &[f64]| {
            let mut text = format!("{HEADER}\n");
            for (i, e) in errors.iter().enumerate() {
                text.push_str(&format!(
                    "{},{},1e-3,1.0,{e},0.0,1.0\n",
                    200 * (i + 1),
                    60 * (i + 1)
                ));
            }
            checkpoints_since_best(&text).unwrap()
        };
        assert_eq!(curve(&[1.5, 1.2, 1.0]), 0);
        assert_eq!(curve(&[1.5, 0.9, 1.0, 1.1]), 2);
        // A tie is no improvement.
        assert_eq!(curve(&[1.0, 1.0]), 1);
        assert_eq!(curve(&[]), 0);
    }

    #[test]
    fn refuses_what_is_not_a_curve() {
        assert!(parse("a,b\n1,2\n").is_err());
        let short = "step,train_seconds\n1,2,3\n";
        assert!(parse(short).unwrap_err().to_string().contains("3 fields"));
    }
}
