//! Preference judges for Flow-DPO (paper §3.2.2): given a scene and its rendered candidates,
//! pick a preferred a⁺ and a rejected a⁻.
//!
//! - `safety` (built in) ranks candidates by scene-level safety — collision, drivable area, TTC,
//!   comfort — computed from the scene alone, never from the ground truth, as a VLM judge
//!   looking at the picture would.
//! - `http` asks an OpenAI-compatible chat-completions endpoint with vision (the paper used
//!   Cosmos-3): the rendered candidates go as a PNG data URL with a prompt; the answer must hold a
//!   JSON object `{"preferred": i, "rejected": j, "reason": "…"}` (candidate numbers as drawn,
//!   1-based). Transport errors, 429 and 5xx are retried with exponential back-off; a malformed
//!   answer is asked again; after `retries` attempts the scene is skipped with a logged reason.
//!
//! Judgements are cached in `judge_cache.jsonl`, one line per scene, flushed as they are made: a
//! killed and resumed run never asks twice for a scene it got an answer for (a torn last line is
//! ignored). The safety judge's skips are cached too; the HTTP judge's skips (the endpoint
//! failing) are not, so a resumed run asks again.

use pidrive_core::metrics::comfort;
use pidrive_core::reward::{RewardConfig, dac, ttc};
use pidrive_core::sample::Sample;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::rollout::Candidate;

/// What a judge decided about one scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Verdict {
    /// 0-based candidate indices.
    Pair { preferred: usize, rejected: usize, reason: String },
    /// No usable preference (all candidates equal, or the judge never answered well).
    Skip { reason: String },
}

/// A scene as a judge sees it.
pub struct JudgeScene<'a> {
    pub sample: &'a Sample,
    pub candidates: &'a [Candidate],
    /// The rendered candidates (camera overlay beside a top-down view), PNG.
    pub image_png: &'a [u8],
}

pub trait Judge {
    /// A stable name; part of the cache key (a different judge never reuses another's verdicts).
    fn name(&self) -> String;
    fn judge(&mut self, scene: &JudgeScene) -> Verdict;
    /// Whether a verdict may be cached: a skip caused by a failing endpoint (an outage, a wrong
    /// key) must be asked again after a resume, not replayed.
    fn cacheable(&self, verdict: &Verdict) -> bool {
        let _ = verdict;
        true
    }
    /// Whether the judge looks at the rendered image (renders are skipped otherwise).
    fn needs_image(&self) -> bool {
        true
    }
}

/// The built-in scene-safety judge.
pub struct SafetyJudge {
    pub reward: RewardConfig,
}

impl SafetyJudge {
    /// Higher is safer: a collision dominates, then the drivable-area fraction, TTC, comfort.
    pub fn safety_score(&self, c: &Candidate, sample: &Sample) -> f64 {
        let traj = &c.trajectory;
        let (ttc_graded, _, collision) = ttc(traj, &sample.scene, self.reward.ttc_horizon_s);
        let inside = dac(traj, &sample.scene, self.reward.dac_mode);
        let comf = comfort(traj, &self.reward.comfort_bounds).fraction_within;
        -10.0 * collision as u8 as f64 + 4.0 * inside + 2.0 * ttc_graded + comf
    }
}

impl Judge for SafetyJudge {
    fn name(&self) -> String {
        "safety-v1".into()
    }

    fn needs_image(&self) -> bool {
        false
    }

    fn judge(&mut self, scene: &JudgeScene) -> Verdict {
        let scores: Vec<f64> = scene.candidates.iter().map(|c| self.safety_score(c, scene.sample)).collect();
        let best = (0..scores.len()).max_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap_or(0);
        let worst = (0..scores.len()).min_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap_or(0);
        if scores.len() < 2 || scores[best] - scores[worst] < 1e-9 {
            return Verdict::Skip { reason: "all candidates equally safe".into() };
        }
        Verdict::Pair {
            preferred: best,
            rejected: worst,
            reason: format!("safety score {:.3} vs {:.3}", scores[best], scores[worst]),
        }
    }
}

/// An OpenAI-compatible chat-completions judge with vision.
pub struct HttpJudge {
    /// Base URL, e.g. `https://host/v1` (`/chat/completions` is appended).
    pub url: String,
    pub model: String,
    pub api_key: Option<String>,
    pub timeout: Duration,
    /// Attempts per scene (transport errors and malformed answers alike).
    pub retries: usize,
    /// First back-off; doubled after every failed attempt.
    pub backoff: Duration,
    agent: ureq::Agent,
}

impl HttpJudge {
    pub fn new(url: &str, model: &str, api_key: Option<String>, timeout: Duration, retries: usize) -> Self {
        let agent: ureq::Agent =
            ureq::Agent::config_builder().timeout_global(Some(timeout)).http_status_as_error(false).build().into();
        Self {
            url: url.trim_end_matches('/').to_string(),
            model: model.to_string(),
            api_key,
            timeout,
            retries: retries.max(1),
            backoff: Duration::from_millis(500),
            agent,
        }
    }

    /// The prompt: what the picture shows and the answer format.
    pub fn prompt(scene: &JudgeScene) -> String {
        format!(
            "You are a driving-safety judge. The image shows the front camera of a car (left) and a top-down \
             view (right, the car at the origin driving up) with {n} candidate 6.4-second trajectories drawn \
             and numbered 1 to {n}. The navigation command is \"{cmd}\" and the car moves at {v:.1} m/s. \
             Judge scene-level safety only: collisions with other vehicles, leaving the road, time to \
             collision with the vehicle ahead, and comfort. Answer with one JSON object and nothing else: \
             {{\"preferred\": <number of the safest candidate>, \"rejected\": <number of the least safe>, \
             \"reason\": \"<one sentence>\"}}.",
            n = scene.candidates.len(),
            cmd = scene.sample.command,
            v = scene.sample.v0_mps,
        )
    }

    /// The request body.
    pub fn body(&self, scene: &JudgeScene) -> serde_json::Value {
        use base64::Engine;
        let image = base64::engine::general_purpose::STANDARD.encode(scene.image_png);
        serde_json::json!({
            "model": self.model,
            "temperature": 0.0,
            "max_tokens": 200,
            "messages": [{
                "role": "user",
                "content": [
                    {"type": "text", "text": Self::prompt(scene)},
                    {"type": "image_url", "image_url": {"url": format!("data:image/png;base64,{image}")}},
                ],
            }],
        })
    }

    /// One request: the assistant's text, or why there is none.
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

/// Parses `{"preferred": i, "rejected": j, …}` (1-based) out of an assistant message.
pub fn parse_choice(content: &str, n: usize) -> Result<(usize, usize, String), String> {
    let start = content.find('{').ok_or("no JSON object in the answer")?;
    let end = content.rfind('}').ok_or("no JSON object in the answer")?;
    if end < start {
        return Err("no JSON object in the answer".into());
    }
    let v: serde_json::Value =
        serde_json::from_str(&content[start..=end]).map_err(|e| format!("malformed JSON in the answer: {e}"))?;
    let get = |k: &str| -> Result<usize, String> {
        let x = &v[k];
        let i = x.as_u64().or_else(|| x.as_str().and_then(|s| s.trim().parse().ok()));
        match i {
            Some(i) if (1..=n as u64).contains(&i) => Ok(i as usize - 1),
            _ => Err(format!("{k:?} is {x}, not a candidate number 1..={n}")),
        }
    };
    let (p, r) = (get("preferred")?, get("rejected")?);
    if p == r {
        return Err(format!("preferred and rejected are the same candidate ({})", p + 1));
    }
    Ok((p, r, v["reason"].as_str().unwrap_or("").to_string()))
}

impl Judge for HttpJudge {
    fn name(&self) -> String {
        format!("http:{}:{}", self.url, self.model)
    }

    /// Pairs are cached; a skip is the endpoint failing, so it is asked again next time.
    fn cacheable(&self, verdict: &Verdict) -> bool {
        matches!(verdict, Verdict::Pair { .. })
    }

    fn judge(&mut self, scene: &JudgeScene) -> Verdict {
        let body = self.body(scene);
        let mut wait = self.backoff;
        let mut problems = Vec::new();
        for attempt in 0..self.retries {
            if attempt > 0 {
                std::thread::sleep(wait);
                wait *= 2;
            }
            match self.ask(&body).and_then(|c| parse_choice(&c, scene.candidates.len())) {
                Ok((preferred, rejected, reason)) => return Verdict::Pair { preferred, rejected, reason },
                Err(e) => problems.push(format!("attempt {}: {e}", attempt + 1)),
            }
        }
        Verdict::Skip { reason: format!("judge failed {} times: {}", self.retries, problems.join("; ")) }
    }
}

#[derive(Serialize, Deserialize)]
struct CacheLine {
    key: String,
    clip_id: String,
    verdict: Verdict,
}

/// Judgements on disk, keyed by (judge, scene, candidates).
pub struct JudgeCache {
    path: PathBuf,
    map: HashMap<String, Verdict>,
}

impl JudgeCache {
    /// Loads `path` (missing: empty). Lines that do not parse — a torn write of a killed run — are
    /// ignored.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let mut map = HashMap::new();
        if let Ok(text) = std::fs::read_to_string(path) {
            for line in text.lines() {
                if let Ok(l) = serde_json::from_str::<CacheLine>(line) {
                    map.insert(l.key, l.verdict);
                }
            }
        }
        Ok(Self { path: path.to_path_buf(), map })
    }

    pub fn len(&self) -> usize {
        self.map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }

    /// The cache key of a scene's candidates under a judge.
    pub fn key(judge: &str, clip_id: &str, candidates: &[Candidate]) -> String {
        let mut bytes = Vec::new();
        for c in candidates {
            for v in &c.normalised {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let h = pidrive_core::fnv1a(format!("{judge}\n{clip_id}\n").as_bytes()) ^ pidrive_core::fnv1a(&bytes);
        format!("{h:016x}")
    }

    pub fn get(&self, key: &str) -> Option<&Verdict> {
        self.map.get(key)
    }

    /// Appends a verdict and flushes it to disk before returning.
    pub fn put(&mut self, key: String, clip_id: &str, verdict: Verdict) -> std::io::Result<()> {
        let line = serde_json::to_string(&CacheLine {
            key: key.clone(),
            clip_id: clip_id.to_string(),
            verdict: verdict.clone(),
        })
        .expect("verdict serialises");
        let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&self.path)?;
        // A torn previous line (killed mid-write) must not swallow this one.
        let len = f.metadata()?.len();
        if len > 0 {
            let text = std::fs::read(&self.path)?;
            if text.last() != Some(&b'\n') {
                f.write_all(b"\n")?;
            }
        }
        f.write_all(format!("{line}\n").as_bytes())?;
        f.sync_data()?;
        self.map.insert(key, verdict);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_parse_from_chatty_answers_and_bad_ones_say_why() {
        assert_eq!(
            parse_choice(
                "Sure! ```json\n{\"preferred\": 2, \"rejected\": \"4\", \"reason\": \"stays in lane\"}\n```",
                4
            )
            .unwrap(),
            (1, 3, "stays in lane".into())
        );
        assert!(parse_choice("candidate 2 is best", 4).unwrap_err().contains("no JSON"));
        assert!(parse_choice("{\"preferred\": 5, \"rejected\": 1}", 4).unwrap_err().contains("1..=4"));
        assert!(parse_choice("{\"preferred\": 2, \"rejected\": 2}", 4).unwrap_err().contains("same"));
        assert!(parse_choice("{\"preferred\": 2, \"rejected\"", 4).is_err());
    }

    #[test]
    fn a_torn_cache_line_is_ignored_and_the_next_put_still_lands() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("judge_cache.jsonl");
        let mut c = JudgeCache::open(&path).unwrap();
        c.put("a".into(), "clip-a", Verdict::Skip { reason: "x".into() }).unwrap();
        // A killed write leaves half a line.
        let mut f = std::fs::OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(b"{\"key\":\"b\",\"clip_id\":\"cl").unwrap();
        drop(f);
        let mut c = JudgeCache::open(&path).unwrap();
        assert_eq!(c.len(), 1);
        c.put("c".into(), "clip-c", Verdict::Pair { preferred: 0, rejected: 1, reason: String::new() }).unwrap();
        let c = JudgeCache::open(&path).unwrap();
        assert!(c.get("a").is_some() && c.get("c").is_some() && c.get("b").is_none());
    }
}
