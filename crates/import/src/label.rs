//! Navigation labels for real clips, which come without a route planner (DESIGN.md §9: the paper
//! labelled them with Gemini 2.5 Flash over the front view and the realised path).
//!
//! - `VlmLabeller` asks an OpenAI-compatible chat-completions endpoint with vision: the front
//!   frame as a PNG data URL and the realised 6.4 s path as text; the answer must hold a JSON
//!   object `{"command": "<one of the five>", "reason": "…"}`. Transport errors, non-200 answers
//!   and malformed answers are retried with exponential back-off. Labels are `command_source =
//!   "vlm"`.
//! - `GeometricLabeller` is the offline fallback: a rule over the realised path (heading change,
//!   peak curvature, lateral offset from the t0 arc). It reads the future, so it is not intent;
//!   its labels say so (`command_source = "geometric"`).
//!
//! `LabelCache` keeps VLM answers in an append-only JSONL file, flushed per label, keyed by
//! (labeller, sample id): a re-run or a resumed import never asks twice; a torn last line (a
//! killed run) is ignored.

use pidrive_core::geometry::{Pose2, unwrap_angles};
use pidrive_core::scene::Command;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

/// What a labeller sees of one sample (t0 frame, x forward, y left).
pub struct LabelInput<'a> {
    pub sample_id: &'a str,
    pub image_png: &'a [u8],
    pub history: &'a [Pose2],
    pub future: &'a [Pose2],
    pub speed_mps: f64,
    pub curvature_per_m: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Label {
    pub command: Command,
    /// `vlm` or `geometric` (the `Sample::command_source`).
    pub source: String,
    pub reason: String,
}

pub trait Labeller: Send + Sync {
    /// Stable; part of the cache key.
    fn name(&self) -> String;
    fn label(&self, input: &LabelInput) -> Result<Label, String>;
}

/// Thresholds of the geometric rule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeometricLabeller {
    /// A turn changes heading by at least this much over the horizon…
    pub turn_heading_rad: f64,
    /// …with a peak curvature at least this (junction radii ≲ 30 m; bends are gentler).
    pub turn_curvature_per_m: f64,
    /// A lane change ends this far sideways of the t0 arc…
    pub lane_change_offset_m: f64,
    /// …and at most this far (more is a turn-off or a manoeuvre we do not name).
    pub lane_change_max_offset_m: f64,
    /// …with a final heading within this of the t0 arc's.
    pub lane_change_heading_rad: f64,
    /// Below this path length the car is standing: `follow lane`.
    pub min_path_m: f64,
}

impl Default for GeometricLabeller {
    fn default() -> Self {
        Self {
            turn_heading_rad: 0.6,
            turn_curvature_per_m: 1.0 / 30.0,
            lane_change_offset_m: 2.2,
            lane_change_max_offset_m: 5.5,
            lane_change_heading_rad: 0.2,
            min_path_m: 3.0,
        }
    }
}

impl GeometricLabeller {
    /// The rule, with the numbers it used.
    pub fn classify(&self, future: &[Pose2], curvature0_per_m: f64) -> (Command, String) {
        let mut pts = vec![Pose2::new(0.0, 0.0, 0.0)];
        pts.extend_from_slice(future);
        let length: f64 = pts.windows(2).map(|w| w[0].position().dist(w[1].position())).sum();
        if length < self.min_path_m || future.is_empty() {
            return (Command::FollowLane, format!("path {length:.1} m: standing"));
        }
        let headings = unwrap_angles(&pts.iter().map(|p| p.heading).collect::<Vec<_>>());
        let dtheta = headings[headings.len() - 1];
        // Peak curvature over ~5 m windows of arc length.
        let mut peak: f64 = 0.0;
        let mut s = vec![0.0];
        for w in pts.windows(2) {
            s.push(s.last().unwrap() + w[0].position().dist(w[1].position()));
        }
        let mut j = 0;
        for i in 0..pts.len() {
            while j < pts.len() && s[j] - s[i] < 5.0 {
                j += 1;
            }
            if j < pts.len() {
                peak = peak.max(((headings[j] - headings[i]) / (s[j] - s[i])).abs());
            }
        }
        if dtheta.abs() >= self.turn_heading_rad && peak >= self.turn_curvature_per_m {
            let c = if dtheta > 0.0 { Command::TurnLeft } else { Command::TurnRight };
            return (c, format!("heading change {dtheta:.2} rad, peak curvature {peak:.3} 1/m"));
        }
        // Lateral offset from the arc the car was on at t0 (a bend followed is not a lane change).
        let k = curvature0_per_m;
        let end = *future.last().unwrap();
        let (ax, ay, ath) = if k.abs() < 1e-6 {
            (length, 0.0, 0.0)
        } else {
            ((k * length).sin() / k, (1.0 - (k * length).cos()) / k, k * length)
        };
        let lateral = -(end.x - ax) * ath.sin() + (end.y - ay) * ath.cos();
        let heading_off = end.heading - ath;
        if (self.lane_change_offset_m..=self.lane_change_max_offset_m).contains(&lateral.abs())
            && heading_off.abs() <= self.lane_change_heading_rad
        {
            let c = if lateral > 0.0 { Command::ChangeLaneLeft } else { Command::ChangeLaneRight };
            return (c, format!("lateral offset {lateral:.2} m from the t0 arc, heading offset {heading_off:.2} rad"));
        }
        (Command::FollowLane, format!("heading change {dtheta:.2} rad, lateral offset {lateral:.2} m"))
    }
}

impl Labeller for GeometricLabeller {
    fn name(&self) -> String {
        "geometric-v1".into()
    }

    fn label(&self, input: &LabelInput) -> Result<Label, String> {
        let (command, reason) = self.classify(input.future, input.curvature_per_m);
        Ok(Label { command, source: "geometric".into(), reason })
    }
}

/// An OpenAI-compatible chat-completions labeller with vision.
pub struct VlmLabeller {
    /// Base URL, e.g. `https://host/v1` (`/chat/completions` is appended).
    pub url: String,
    pub model: String,
    pub api_key: Option<String>,
    pub retries: usize,
    pub backoff: Duration,
    agent: ureq::Agent,
}

impl VlmLabeller {
    pub fn new(url: &str, model: &str, api_key: Option<String>, timeout: Duration, retries: usize) -> Self {
        let agent: ureq::Agent =
            ureq::Agent::config_builder().timeout_global(Some(timeout)).http_status_as_error(false).build().into();
        Self {
            url: url.trim_end_matches('/').to_string(),
            model: model.to_string(),
            api_key,
            retries: retries.max(1),
            backoff: Duration::from_millis(500),
            agent,
        }
    }

    pub fn prompt(input: &LabelInput) -> String {
        let path: Vec<String> = input
            .future
            .iter()
            .enumerate()
            .filter(|(i, _)| (i + 1) % 10 == 0 || i + 1 == input.future.len())
            .map(|(i, p)| format!("t+{:.1}s: ({:.1}, {:.1})", (i + 1) as f64 * 0.1, p.x, p.y))
            .collect();
        format!(
            "You label driving data with the navigation command the driver was following. The image is the \
             front camera of the car at time t0. The car's realised path after t0, in its own frame at t0 \
             (x metres forward, y metres to the left), was: {path}. Its speed at t0 was {v:.1} m/s. Name the \
             route intent at t0: \"turn left\" or \"turn right\" only for a turn at a junction or into another \
             road, \"change lane left\" or \"change lane right\" for a lane change, and \"follow lane\" \
             otherwise — following a bend of the road is \"follow lane\". Answer with one JSON object and \
             nothing else: {{\"command\": \"<follow lane | turn left | turn right | change lane left | change \
             lane right>\", \"reason\": \"<one sentence>\"}}.",
            path = path.join(", "),
            v = input.speed_mps,
        )
    }

    pub fn body(&self, input: &LabelInput) -> serde_json::Value {
        use base64::Engine;
        let image = base64::engine::general_purpose::STANDARD.encode(input.image_png);
        serde_json::json!({
            "model": self.model,
            "temperature": 0.0,
            "max_tokens": 200,
            "messages": [{
                "role": "user",
                "content": [
                    {"type": "text", "text": Self::prompt(input)},
                    {"type": "image_url", "image_url": {"url": format!("data:image/png;base64,{image}")}},
                ],
            }],
        })
    }

    fn ask(&self, body: &serde_json::Value) -> Result<String, String> {
        let mut req = self.agent.post(&format!("{}/chat/completions", self.url)).content_type("application/json");
        if let Some(key) = &self.api_key {
            req = req.header("Authorization", &format!("Bearer {key}"));
        }
        let mut resp = req.send(body.to_string()).map_err(|e| format!("transport: {e}"))?;
        let status = resp.status().as_u16();
        let text = resp.body_mut().read_to_string().map_err(|e| format!("reading the answer: {e}"))?;
        if status != 200 {
            return Err(format!("HTTP {status}: {}", text.chars().take(200).collect::<String>()));
        }
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("answer is not JSON: {e}"))?;
        v["choices"][0]["message"]["content"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| "answer has no choices[0].message.content".to_string())
    }
}

/// Parses `{"command": "…", "reason": "…"}` out of an assistant message.
pub fn parse_command(content: &str) -> Result<(Command, String), String> {
    let (start, end) = (content.find('{'), content.rfind('}'));
    let (Some(start), Some(end)) = (start, end) else { return Err("no JSON object in the answer".into()) };
    if end < start {
        return Err("no JSON object in the answer".into());
    }
    let v: serde_json::Value =
        serde_json::from_str(&content[start..=end]).map_err(|e| format!("malformed JSON in the answer: {e}"))?;
    let text = v["command"].as_str().ok_or_else(|| format!("\"command\" is {}, not a string", v["command"]))?;
    let command: Command = text.parse().map_err(|e| format!("{e}"))?;
    if command == Command::Drive {
        return Err("\"drive\" is the dropout command, not a label".into());
    }
    Ok((command, v["reason"].as_str().unwrap_or("").to_string()))
}

impl Labeller for VlmLabeller {
    fn name(&self) -> String {
        format!("vlm:{}:{}", self.url, self.model)
    }

    fn label(&self, input: &LabelInput) -> Result<Label, String> {
        let body = self.body(input);
        let mut wait = self.backoff;
        let mut problems = Vec::new();
        for attempt in 0..self.retries {
            if attempt > 0 {
                std::thread::sleep(wait);
                wait *= 2;
            }
            match self.ask(&body).and_then(|c| parse_command(&c)) {
                Ok((command, reason)) => return Ok(Label { command, source: "vlm".into(), reason }),
                Err(e) => problems.push(format!("attempt {}: {e}", attempt + 1)),
            }
        }
        Err(format!("labeller failed {} times: {}", self.retries, problems.join("; ")))
    }
}

#[derive(Serialize, Deserialize)]
struct CacheLine {
    key: String,
    sample_id: String,
    label: Label,
}

/// Labels on disk (append-only JSONL, flushed per label), shared by the import threads.
pub struct LabelCache {
    path: PathBuf,
    map: Mutex<HashMap<String, Label>>,
}

impl LabelCache {
    /// Loads `path` (missing: empty); unparseable lines — a torn write — are ignored.
    pub fn open(path: &Path) -> Self {
        let mut map = HashMap::new();
        if let Ok(text) = std::fs::read_to_string(path) {
            for line in text.lines() {
                if let Ok(l) = serde_json::from_str::<CacheLine>(line) {
                    map.insert(l.key, l.label);
                }
            }
            // A torn last line must not swallow the next label: end it.
            if !text.is_empty() && !text.ends_with('\n') {
                let _ = std::fs::OpenOptions::new().append(true).open(path).and_then(|mut f| f.write_all(b"\n"));
            }
        }
        Self { path: path.to_path_buf(), map: Mutex::new(map) }
    }

    pub fn len(&self) -> usize {
        self.map.lock().unwrap().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn key(labeller: &str, sample_id: &str) -> String {
        format!("{:016x}", pidrive_core::fnv1a(format!("{labeller}\n{sample_id}").as_bytes()))
    }

    pub fn get(&self, key: &str) -> Option<Label> {
        self.map.lock().unwrap().get(key).cloned()
    }

    pub fn put(&self, key: &str, sample_id: &str, label: &Label) -> std::io::Result<()> {
        let mut map = self.map.lock().unwrap();
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&self.path)?;
        let line = CacheLine { key: key.to_string(), sample_id: sample_id.to_string(), label: label.clone() };
        let text = serde_json::to_string(&line).expect("label serialises");
        writeln!(f, "{text}")?;
        f.sync_data()?;
        map.insert(key.to_string(), label.clone());
        Ok(())
    }
}

/// The labeller an import uses: the primary (VLM or geometric) through the cache, and the
/// geometric rule when the primary fails (the label then says `geometric`, and the failure is
/// returned for the import's log).
pub struct LabelPipeline {
    pub primary: Box<dyn Labeller>,
    pub fallback: GeometricLabeller,
    pub cache: Option<LabelCache>,
}

impl LabelPipeline {
    pub fn geometric() -> Self {
        Self { primary: Box::new(GeometricLabeller::default()), fallback: GeometricLabeller::default(), cache: None }
    }

    /// The label and, if the primary failed, why.
    pub fn label(&self, input: &LabelInput) -> (Label, Option<String>) {
        let name = self.primary.name();
        let key = LabelCache::key(&name, input.sample_id);
        if let Some(l) = self.cache.as_ref().and_then(|c| c.get(&key)) {
            return (l, None);
        }
        match self.primary.label(input) {
            Ok(l) => {
                let mut problem = None;
                if let Some(c) = &self.cache
                    && let Err(e) = c.put(&key, input.sample_id, &l)
                {
                    problem = Some(format!("label cache {}: {e}", c.path.display()));
                }
                (l, problem)
            }
            Err(e) => {
                let l = self.fallback.label(input).expect("the geometric rule always answers");
                (l, Some(format!("{name}: {e}")))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arc(v: f64, kappa: f64, lateral: impl Fn(f64) -> f64) -> Vec<Pose2> {
        (1..=64)
            .map(|i| {
                let s = v * i as f64 * 0.1;
                let (x, y, th) = if kappa == 0.0 {
                    (s, 0.0, 0.0)
                } else {
                    ((kappa * s).sin() / kappa, (1.0 - (kappa * s).cos()) / kappa, kappa * s)
                };
                Pose2::new(x - th.sin() * lateral(s), y + th.cos() * lateral(s), th)
            })
            .collect()
    }

    #[test]
    fn geometric_rule_tells_turns_bends_and_lane_changes_apart() {
        let g = GeometricLabeller::default();
        // A junction turn: R = 12 m at 5 m/s (heading change 2.7 rad).
        assert_eq!(g.classify(&arc(5.0, 1.0 / 12.0, |_| 0.0), 1.0 / 12.0).0, Command::TurnLeft);
        assert_eq!(g.classify(&arc(5.0, -1.0 / 12.0, |_| 0.0), -1.0 / 12.0).0, Command::TurnRight);
        // A highway bend: R = 300 m at 28 m/s turns 0.6 rad but is a bend.
        assert_eq!(g.classify(&arc(28.0, 1.0 / 300.0, |_| 0.0), 1.0 / 300.0).0, Command::FollowLane);
        // A lane change to the left on that bend: 3.5 m sideways, smoothly.
        let lc = arc(28.0, 1.0 / 300.0, |s| 3.5 * (s / 120.0).min(1.0).powi(2) * (3.0 - 2.0 * (s / 120.0).min(1.0)));
        assert_eq!(g.classify(&lc, 1.0 / 300.0).0, Command::ChangeLaneLeft);
        // Standing still.
        assert_eq!(g.classify(&vec![Pose2::new(0.0, 0.0, 0.0); 64], 0.0).0, Command::FollowLane);
    }

    #[test]
    fn commands_parse_out_of_chatty_answers() {
        assert_eq!(
            parse_command("Sure! {\"command\": \"turn_left\", \"reason\": \"junction\"}").unwrap().0,
            Command::TurnLeft
        );
        assert!(parse_command("{\"command\": \"drive\"}").is_err());
        assert!(parse_command("{\"command\": \"fly\"}").is_err());
        assert!(parse_command("no json").is_err());
    }
}
