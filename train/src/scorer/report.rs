//! Per-scene results of one or more planners ("variants") on the same
//! scenes, and everything `eval` and `score` print from them: means overall
//! and per stratum ([`Stratum`]), tables, JSON, and `--per-scene` JSON lines
//! (`docs/SCORER.md`, "Reports").

use super::strata::Stratum;
use super::{Metrics, Summary, METRIC_NAMES};
use crate::world::Scene;
use anyhow::{ensure, Context};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::Path;

/// One variant's result on one scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scored {
    pub metrics: Metrics,
    /// Index of the selected candidate, for planners that select one.
    pub selected: Option<usize>,
}

/// One scene: its name, stratum, whether it has traffic signals, and a
/// result per variant.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub name: String,
    pub stratum: Stratum,
    /// The scene has traffic lights (issue 16's TLC bar is over these).
    pub signal: bool,
    pub results: Vec<Scored>,
}

/// Results of `variants` on scenes, in scene order.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub variants: Vec<String>,
    pub rows: Vec<Row>,
}

impl Report {
    pub fn new(variants: Vec<String>) -> Self {
        Report {
            variants,
            rows: Vec::new(),
        }
    }

    /// Appends `scene`'s results (one per variant, in variant order).
    pub fn push(&mut self, scene: &Scene, results: Vec<Scored>) -> anyhow::Result<()> {
        ensure!(
            results.len() == self.variants.len(),
            "{}: {} results for {} variants",
            scene.name,
            results.len(),
            self.variants.len()
        );
        self.rows.push(Row {
            name: scene.name.clone(),
            stratum: Stratum::of(scene),
            signal: !scene.traffic_lights.is_empty(),
            results,
        });
        Ok(())
    }

    /// Per-scene metrics of variant `v` (scene order), over the scenes of
    /// `stratum` or all of them.
    pub fn metrics(&self, v: usize, stratum: Option<Stratum>) -> Vec<Metrics> {
        self.rows
            .iter()
            .filter(|r| stratum.is_none_or(|s| r.stratum == s))
            .filter_map(|r| r.results.get(v).map(|x| x.metrics))
            .collect()
    }

    /// Mean metrics of every variant, in variant order.
    pub fn summaries(&self, stratum: Option<Stratum>) -> Vec<(&str, Summary)> {
        self.summaries_where(|r| stratum.is_none_or(|s| r.stratum == s))
    }

    /// Mean metrics of every variant over the scenes with traffic signals.
    pub fn signal_summaries(&self) -> Vec<(&str, Summary)> {
        self.summaries_where(|r| r.signal)
    }

    fn summaries_where(&self, keep: impl Fn(&Row) -> bool) -> Vec<(&str, Summary)> {
        self.variants
            .iter()
            .enumerate()
            .map(|(v, n)| {
                let m: Vec<Metrics> = self
                    .rows
                    .iter()
                    .filter(|r| keep(r))
                    .filter_map(|r| r.results.get(v).map(|x| x.metrics))
                    .collect();
                (n.as_str(), Summary::of(&m))
            })
            .collect()
    }

    /// Number of scenes with traffic signals.
    pub fn signal_scenes(&self) -> usize {
        self.rows.iter().filter(|r| r.signal).count()
    }

    /// The strata that hold at least one scene, in [`Stratum::ALL`] order.
    pub fn strata(&self) -> Vec<Stratum> {
        Stratum::ALL
            .into_iter()
            .filter(|s| self.rows.iter().any(|r| r.stratum == *s))
            .collect()
    }

    /// `{NAME: Summary}` of every variant.
    pub fn variants_json(&self, stratum: Option<Stratum>) -> anyhow::Result<serde_json::Value> {
        summaries_json(self.summaries(stratum))
    }

    /// `{NAME: Summary}` of every variant over the scenes with signals.
    pub fn signal_variants_json(&self) -> anyhow::Result<serde_json::Value> {
        summaries_json(self.signal_summaries())
    }

    /// `{STRATUM: f(stratum)}` over the non-empty strata.
    pub fn strata_json(
        &self,
        f: impl Fn(Stratum) -> anyhow::Result<serde_json::Value>,
    ) -> anyhow::Result<serde_json::Value> {
        let mut m = serde_json::Map::new();
        for s in self.strata() {
            m.insert(s.name().to_string(), f(s)?);
        }
        Ok(serde_json::Value::Object(m))
    }

    /// The `--per-scene` line of row `i`: `{"name", "stratum", "variants":
    /// {NAME: {nc, …, epdms, selected}}}` (`selected` null for planners
    /// without candidates).
    pub fn row_json(&self, row: &Row) -> anyhow::Result<serde_json::Value> {
        let mut vars = serde_json::Map::new();
        for (n, r) in self.variants.iter().zip(&row.results) {
            let mut v = serde_json::to_value(r.metrics)?;
            if let Some(o) = v.as_object_mut() {
                o.insert("selected".into(), serde_json::json!(r.selected));
            }
            vars.insert(n.clone(), v);
        }
        Ok(serde_json::json!({
            "name": row.name,
            "stratum": row.stratum.name(),
            "signal": row.signal,
            "variants": vars,
        }))
    }

    /// Writes one [`Report::row_json`] line per scene to `path`.
    pub fn write_per_scene(&self, path: &Path) -> anyhow::Result<()> {
        let f =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut w = std::io::BufWriter::new(f);
        for row in &self.rows {
            serde_json::to_writer(&mut w, &self.row_json(row)?)?;
            w.write_all(b"\n")?;
        }
        w.flush()
            .with_context(|| format!("writing {}", path.display()))
    }

    /// One table (a row per variant, a column per metric) overall, then one
    /// per non-empty stratum, then one over the scenes with signals.
    pub fn print_tables(&self) {
        let strata = self.strata();
        let mut sections: Vec<(String, Vec<(&str, Summary)>)> = Vec::new();
        let all = self.summaries(None);
        let count = |s: &[(&str, Summary)]| s.first().map_or(0, |x| x.1.scenes);
        sections.push((format!("all scenes ({})", count(&all)), all));
        for st in strata {
            let s = self.summaries(Some(st));
            sections.push((format!("\nstratum {} ({} scenes)", st.name(), count(&s)), s));
        }
        if self.signal_scenes() > 0 {
            let s = self.signal_summaries();
            sections.push((format!("\nscenes with traffic signals ({})", count(&s)), s));
        }
        for (title, s) in sections {
            println!("{title}");
            print!("{:<14}", "variant");
            for name in METRIC_NAMES {
                print!(" {name:>6}");
            }
            println!();
            for (name, v) in &s {
                print!("{name:<14}");
                for x in v.mean.values() {
                    print!(" {x:>6.4}");
                }
                println!();
            }
        }
    }
}

/// `{NAME: Summary}` of `s`.
fn summaries_json(s: Vec<(&str, Summary)>) -> anyhow::Result<serde_json::Value> {
    let mut m = serde_json::Map::new();
    for (n, v) in s {
        m.insert(n.to_string(), serde_json::to_value(v)?);
    }
    Ok(serde_json::Value::Object(m))
}

/// A progress bar on stderr (`{msg} [bar] pos/len elapsed eta`).
pub fn progress_bar(len: u64, msg: &'static str) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(Some(len), indicatif::ProgressDrawTarget::stderr());
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
    {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message(msg);
    pb
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scorer::{planners, score_scene};
    use crate::world::fixtures;

    #[test]
    fn means_overall_and_per_stratum_and_per_scene_lines() {
        let moving = fixtures::straight_road(1, 3.5, 8.0);
        let mut stopped = moving.clone();
        stopped.name = "stopped".into();
        stopped.ego.velocity = [0.0, 0.0];
        let mut r = Report::new(vec!["cv".into(), "expert".into()]);
        for s in [&moving, &stopped, &moving] {
            let res = vec![
                Scored {
                    metrics: score_scene(s, &mut planners::cv),
                    selected: None,
                },
                Scored {
                    metrics: score_scene(s, &mut planners::expert),
                    selected: Some(3),
                },
            ];
            r.push(s, res).unwrap();
        }
        assert!(r.push(&moving, vec![]).is_err());
        assert_eq!(r.strata().len(), 2);
        let all = r.summaries(None);
        assert_eq!(all[0].1.scenes, 3);
        let st = Stratum::of(&stopped);
        assert_eq!(st.name(), "road-stopped");
        let one = r.summaries(Some(st));
        assert_eq!(one[1].1, Summary::of(&[r.rows[1].results[1].metrics]));
        let j = r.strata_json(|s| r.variants_json(Some(s))).unwrap();
        assert_eq!(j["road-stopped"]["expert"]["scenes"], 1);
        assert_eq!(j["road-moving"]["cv"]["scenes"], 2);
        assert!(j.get("junction-slow").is_none());
        let line = r.row_json(&r.rows[1]).unwrap();
        assert_eq!(line["name"], "stopped");
        assert_eq!(line["stratum"], "road-stopped");
        assert_eq!(line["variants"]["expert"]["selected"], 3);
        assert!(line["variants"]["cv"]["selected"].is_null());
        assert_eq!(line["variants"]["cv"].as_object().unwrap().len(), 11);
        assert_eq!(line["signal"], false);
        assert_eq!(r.signal_scenes(), 0);
        assert_eq!(r.signal_summaries()[0].1.scenes, 0);
        // A scene with a traffic light counts in the signal subset only.
        let mut lit = moving.clone();
        lit.traffic_lights = vec![fixtures::red_light(1, (30.0, 31.0), (-2.0, 2.0))];
        assert!(!lit.traffic_lights.is_empty());
        let res = vec![
            Scored {
                metrics: score_scene(&lit, &mut planners::cv),
                selected: None,
            };
            2
        ];
        r.push(&lit, res).unwrap();
        assert_eq!(r.signal_scenes(), 1);
        let sig = r.signal_summaries();
        assert_eq!(sig[0].1, Summary::of(&[r.rows[3].results[0].metrics]));
        assert_eq!(r.signal_variants_json().unwrap()["cv"]["scenes"], 1);
        assert_eq!(r.row_json(&r.rows[3]).unwrap()["signal"], true);
    }
}
