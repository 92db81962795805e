//! Top-down SVG plots of a row: the first traced trial's world (static obstacles filled,
//! moving ones as their traces with their position at the end of that flight) and every
//! traced trial's path, green for successes and red for failures, collisions crossed.

use svg::node::element::{Circle, Line, Polygon, Polyline, Rectangle, Text};
use svg::Document;

use crate::bench::RowReport;
use crate::episode::{Flight, Outcome};
use crate::scenario::Scenario;
use crate::world::{Footprint, Obstacle};

const PX_PER_M: f64 = 24.0;
const PALETTE: [&str; 8] =
    ["#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#aec7e8"];

struct View {
    x0: f64,
    y1: f64,
}

impl View {
    fn pt(&self, p: [f64; 2]) -> (f64, f64) {
        ((p[0] - self.x0) * PX_PER_M, (self.y1 - p[1]) * PX_PER_M)
    }
    fn pts(&self, ps: impl Iterator<Item = [f64; 2]>) -> String {
        ps.map(|p| {
            let (x, y) = self.pt(p);
            format!("{x:.1},{y:.1}")
        })
        .collect::<Vec<_>>()
        .join(" ")
    }
}

fn shape(view: &View, o: &Obstacle, pos: [f64; 2], fill: &str, opacity: f64) -> Box<dyn svg::Node> {
    match o.footprint {
        Footprint::Cylinder { radius } => {
            let (x, y) = view.pt(pos);
            Box::new(
                Circle::new()
                    .set("cx", x)
                    .set("cy", y)
                    .set("r", radius * PX_PER_M)
                    .set("fill", fill)
                    .set("fill-opacity", opacity),
            )
        }
        Footprint::Box { half, yaw, .. } => {
            let (s, c) = yaw.sin_cos();
            let corners =
                [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]].map(|[a, b]: [f64; 2]| {
                    let (lx, ly) = (a * half[0], b * half[1]);
                    [pos[0] + c * lx - s * ly, pos[1] + s * lx + c * ly]
                });
            Box::new(
                Polygon::new()
                    .set("points", view.pts(corners.into_iter()))
                    .set("fill", fill)
                    .set("fill-opacity", opacity),
            )
        }
    }
}

/// The plot of a row as SVG text; `flights` should carry traces (the first ones do when
/// they were run with `traced > 0`).
pub fn row_svg(scn: &Scenario, report: &RowReport, flights: &[Flight]) -> String {
    let traced: Vec<&Flight> = flights.iter().filter(|f| f.trace.is_some()).collect();
    let first = traced.first().copied().or(flights.first());
    let inst = first.map(|f| scn.instantiate(f.seed));
    let (s, g) = inst.as_ref().map_or((scn.flight.start, scn.flight.goal), |i| (i.start, i.goal));
    let x0 = scn.field.x[0].min(s[0]).min(g[0]) - 2.0;
    let x1 = scn.field.x[1].max(s[0]).max(g[0]) + 2.0;
    let y0 = scn.field.y[0].min(s[1]).min(g[1]) - 2.0;
    let y1 = scn.field.y[1].max(s[1]).max(g[1]) + 2.0;
    let view = View { x0, y1 };
    let (w, h) = ((x1 - x0) * PX_PER_M, (y1 - y0) * PX_PER_M + 40.0);
    let mut doc = Document::new()
        .set("xmlns", "http://www.w3.org/2000/svg")
        .set("width", w.round())
        .set("height", h.round())
        .set("viewBox", (0, 0, w.round(), h.round()))
        .add(Rectangle::new().set("width", "100%").set("height", "100%").set("fill", "white"));
    // The field.
    let (fx, fy) = view.pt([scn.field.x[0], scn.field.y[1]]);
    doc = doc.add(
        Rectangle::new()
            .set("x", fx)
            .set("y", fy)
            .set("width", (scn.field.x[1] - scn.field.x[0]) * PX_PER_M)
            .set("height", (scn.field.y[1] - scn.field.y[0]) * PX_PER_M)
            .set("fill", "#f4f4f4")
            .set("stroke", "#bbbbbb"),
    );
    if let (Some(inst), Some(f)) = (inst.as_ref(), first) {
        let trace = f.trace.as_ref();
        for (k, o) in inst.world.obstacles.iter().enumerate() {
            if !o.is_dynamic() {
                doc = doc.add(shape(&view, o, o.pos, "#555555", 0.9));
                continue;
            }
            let colour = PALETTE[k % PALETTE.len()];
            if let Some(t) = trace {
                let path = t.obstacles.iter().filter_map(|ps| ps.get(k).copied());
                doc = doc.add(
                    Polyline::new()
                        .set("points", view.pts(path))
                        .set("fill", "none")
                        .set("stroke", colour)
                        .set("stroke-opacity", 0.45)
                        .set("stroke-width", 1.5),
                );
                let end = t.obstacles.last().and_then(|ps| ps.get(k).copied()).unwrap_or(o.pos);
                doc = doc.add(shape(&view, o, end, colour, 0.55));
            } else {
                doc = doc.add(shape(&view, o, o.pos, colour, 0.55));
            }
        }
    }
    for f in &traced {
        let Some(t) = &f.trace else { continue };
        let colour = if f.outcome == Outcome::Success { "#2ca02c" } else { "#d62728" };
        doc = doc.add(
            Polyline::new()
                .set("points", view.pts(t.drone.iter().map(|p| [p[0], p[1]])))
                .set("fill", "none")
                .set("stroke", colour)
                .set("stroke-width", 2.0)
                .set("stroke-opacity", 0.8),
        );
        if let Some(c) = f.collision_at {
            let (x, y) = view.pt([c[0], c[1]]);
            for (dx, dy) in [(6.0, 6.0), (6.0, -6.0)] {
                doc = doc.add(
                    Line::new()
                        .set("x1", x - dx)
                        .set("y1", y - dy)
                        .set("x2", x + dx)
                        .set("y2", y + dy)
                        .set("stroke", "#d62728")
                        .set("stroke-width", 3),
                );
            }
        }
    }
    for (p, colour) in [(s, "#000000"), (g, "#2ca02c")] {
        let (x, y) = view.pt([p[0], p[1]]);
        doc = doc.add(
            Circle::new()
                .set("cx", x)
                .set("cy", y)
                .set("r", 6)
                .set("fill", "none")
                .set("stroke", colour)
                .set("stroke-width", 2),
        );
    }
    let lines = [
        format!(
            "{} / {}: {:.0} % of {} trials ({} drawn)",
            report.row,
            report.controller,
            100.0 * report.success_rate,
            report.trials,
            traced.len()
        ),
        "paths: green success, red failure, X collision; grey: static; colour: movers (first trial)".to_string(),
    ];
    for (k, line) in lines.into_iter().enumerate() {
        doc = doc.add(
            Text::new(line)
                .set("x", 6)
                .set("y", h - 26.0 + 13.0 * k as f64)
                .set("font-family", "sans-serif")
                .set("font-size", if k == 0 { 11 } else { 8 }),
        );
    }
    doc.to_string()
}
