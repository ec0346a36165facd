//! The dataset's metadata as the `physical-ai-av` devkit (0.2.3) reads it:
//!
//! - `features.csv`: one row per feature (`feature`, `directory`, `chunk_path`,
//!   `clip_files_in_zip`). `chunk_path` is a Python format template over `chunk_id`
//!   (`camera/camera_front_wide_120fov/camera_front_wide_120fov.chunk_{chunk_id:04d}.zip`);
//!   `clip_files_in_zip` is a JSON object of member aliases (`video`, `frame_timestamps`,
//!   `blurred_boxes`, `egomotion`) to templates over `clip_id`, empty for non-zip features.
//!   This mirrors `Features.get_chunk_feature_filename` / `get_clip_files_in_zip`.
//! - `clip_index.parquet`: indexed by `clip_id`, with `chunk` and `split`.
//! - `splits/<name>.parquet`: indexed by `clip_id`, column `split`; overrides `clip_index`'s split
//!   (the devkit uses `splits/default.parquet` when it exists, or the one named).

use crate::ImportError;
use crate::table::Table;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// One row of `features.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureSpec {
    pub feature: String,
    pub directory: String,
    pub chunk_path: String,
    /// Member alias → template over `clip_id`; `None` for a feature stored as a per-chunk file.
    pub clip_files_in_zip: Option<BTreeMap<String, String>>,
}

/// The parsed `features.csv`.
#[derive(Clone, Debug, Default)]
pub struct Features {
    pub file: String,
    pub specs: BTreeMap<String, FeatureSpec>,
}

/// A value a template placeholder is filled with.
#[derive(Clone, Copy, Debug)]
pub enum TemplateValue<'a> {
    Int(i64),
    Str(&'a str),
}

/// Expands a Python `str.format` template with named fields: `{name}`, `{name:04d}` (zero-padded
/// or plain width, `d` for integers), `{{` and `}}`.
pub fn expand_template(template: &str, values: &[(&str, TemplateValue)]) -> Result<String, String> {
    let mut out = String::new();
    let mut chars = template.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '{' if chars.peek() == Some(&'{') => {
                chars.next();
                out.push('{');
            }
            '}' if chars.peek() == Some(&'}') => {
                chars.next();
                out.push('}');
            }
            '{' => {
                let mut field = String::new();
                loop {
                    match chars.next() {
                        Some('}') => break,
                        Some(ch) => field.push(ch),
                        None => return Err(format!("unclosed '{{' in template {template:?}")),
                    }
                }
                let (name, spec) = field.split_once(':').unwrap_or((&field, ""));
                let value = values.iter().find(|(n, _)| *n == name).map(|(_, v)| *v).ok_or_else(|| {
                    format!("template {template:?} uses {{{name}}}, which the importer does not know")
                })?;
                out.push_str(&format_field(value, spec).map_err(|e| format!("template {template:?}: {e}"))?);
            }
            '}' => return Err(format!("single '}}' in template {template:?}")),
            c => out.push(c),
        }
    }
    Ok(out)
}

fn format_field(value: TemplateValue, spec: &str) -> Result<String, String> {
    match value {
        TemplateValue::Str(s) if spec.is_empty() || spec == "s" => Ok(s.to_string()),
        TemplateValue::Str(_) => Err(format!("format spec {spec:?} on a string")),
        TemplateValue::Int(i) => {
            let spec = spec.strip_suffix('d').unwrap_or(spec);
            let (zero, width) = match spec.strip_prefix('0') {
                Some(w) => (true, w),
                None => (false, spec),
            };
            let width: usize =
                if width.is_empty() { 0 } else { width.parse().map_err(|_| format!("format spec {spec:?}"))? };
            Ok(if zero { format!("{i:0width$}") } else { format!("{i:width$}") })
        }
    }
}

/// RFC 4180 CSV: quoted fields with `""` escapes and embedded commas and newlines.
pub fn parse_csv(text: &str) -> Result<Vec<Vec<String>>, String> {
    let mut rows = Vec::new();
    let mut row = Vec::new();
    let mut field = String::new();
    let mut quoted = false;
    let mut chars = text.chars().peekable();
    let mut any = false;
    while let Some(c) = chars.next() {
        any = true;
        if quoted {
            match c {
                '"' if chars.peek() == Some(&'"') => {
                    chars.next();
                    field.push('"');
                }
                '"' => quoted = false,
                c => field.push(c),
            }
            continue;
        }
        match c {
            '"' => quoted = true,
            ',' => row.push(std::mem::take(&mut field)),
            '\r' => {}
            '\n' => {
                row.push(std::mem::take(&mut field));
                rows.push(std::mem::take(&mut row));
                any = false;
            }
            c => field.push(c),
        }
    }
    if quoted {
        return Err("unterminated quoted field".into());
    }
    if any {
        row.push(field);
        rows.push(row);
    }
    Ok(rows)
}

impl Features {
    pub fn load(path: &Path) -> Result<Self, ImportError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| {
            ImportError::file(&file, format!("{e} (HINT: --root must be the dataset folder holding features.csv)"))
        })?;
        Self::parse(&text, &file)
    }

    pub fn parse(text: &str, file: &str) -> Result<Self, ImportError> {
        let rows = parse_csv(text).map_err(|e| ImportError::file(file, e))?;
        let header = rows.first().ok_or_else(|| ImportError::file(file, "empty file"))?;
        let col = |name: &str| {
            header
                .iter()
                .position(|h| h.trim() == name)
                .ok_or_else(|| ImportError::file(file, format!("no column {name:?} (header: {})", header.join(","))))
        };
        let (cf, cd, cp, cz) = (col("feature")?, col("directory")?, col("chunk_path")?, col("clip_files_in_zip")?);
        let mut specs = BTreeMap::new();
        for (i, row) in rows.iter().enumerate().skip(1) {
            if row.iter().all(|f| f.trim().is_empty()) {
                continue;
            }
            let get = |c: usize| row.get(c).map(|s| s.trim().to_string()).unwrap_or_default();
            let zip = get(cz);
            let clip_files_in_zip = if zip.is_empty() {
                None
            } else {
                Some(serde_json::from_str::<BTreeMap<String, String>>(&zip).map_err(|e| {
                    ImportError::file(
                        file,
                        format!("line {}: clip_files_in_zip is not a JSON object of strings: {e}", i + 1),
                    )
                })?)
            };
            let spec = FeatureSpec { feature: get(cf), directory: get(cd), chunk_path: get(cp), clip_files_in_zip };
            specs.insert(spec.feature.clone(), spec);
        }
        Ok(Self { file: file.to_string(), specs })
    }

    pub fn get(&self, feature: &str) -> Result<&FeatureSpec, ImportError> {
        self.specs.get(feature).ok_or_else(|| {
            ImportError::file(
                &self.file,
                format!("no feature {feature:?} (has: {})", self.specs.keys().cloned().collect::<Vec<_>>().join(", ")),
            )
        })
    }

    /// The chunk file of `feature`, relative to the dataset root.
    pub fn chunk_file(&self, feature: &str, chunk: i64) -> Result<String, ImportError> {
        expand_template(&self.get(feature)?.chunk_path, &[("chunk_id", TemplateValue::Int(chunk))])
            .map_err(|e| ImportError::file(&self.file, e))
    }

    /// The zip members of `clip_id` for `feature`, by alias.
    pub fn clip_files(&self, feature: &str, clip_id: &str) -> Result<BTreeMap<String, String>, ImportError> {
        let spec = self.get(feature)?;
        let templates = spec
            .clip_files_in_zip
            .as_ref()
            .ok_or_else(|| ImportError::file(&self.file, format!("feature {feature:?} is not chunked as zip files")))?;
        templates
            .iter()
            .map(|(k, t)| {
                expand_template(t, &[("clip_id", TemplateValue::Str(clip_id))])
                    .map(|v| (k.clone(), v))
                    .map_err(|e| ImportError::file(&self.file, e))
            })
            .collect()
    }
}

/// One clip of `clip_index.parquet` (with the split override applied).
#[derive(Clone, Debug, PartialEq)]
pub struct ClipEntry {
    pub clip_id: String,
    pub chunk: i64,
    pub split: String,
}

/// Reads `clip_index.parquet` and applies `splits/<split_name>.parquet` (or `splits/default.parquet`
/// when present and no name is given), as the devkit does. Clips the split file does not label
/// keep no split and are reported by the caller.
pub fn load_clip_index(root: &Path, split_name: Option<&str>) -> Result<Vec<ClipEntry>, ImportError> {
    let path = root.join("clip_index.parquet");
    let table = Table::from_path(&path)?;
    let ids = table.clip_ids()?;
    let chunks = table.i64s("chunk")?;
    let splits = if table.has_column("split") { table.strings("split")? } else { vec![None; ids.len()] };
    let mut clips: Vec<ClipEntry> = ids
        .into_iter()
        .zip(chunks)
        .zip(splits)
        .map(|((clip_id, chunk), split)| ClipEntry { clip_id, chunk, split: split.unwrap_or_default() })
        .collect();
    let split_file: Option<PathBuf> = match split_name {
        Some(name) => Some(root.join("splits").join(format!("{name}.parquet"))),
        None => Some(root.join("splits/default.parquet")).filter(|p| p.exists()),
    };
    if let Some(file) = split_file {
        let t = Table::from_path(&file)?;
        let labels: HashMap<String, Option<String>> = t.clip_ids()?.into_iter().zip(t.strings("split")?).collect();
        let known: std::collections::HashSet<&str> = clips.iter().map(|c| c.clip_id.as_str()).collect();
        let unknown: Vec<&String> = labels.keys().filter(|k| !known.contains(k.as_str())).take(3).collect();
        if !unknown.is_empty() {
            return Err(ImportError::file(
                &file.display().to_string(),
                format!("labels clips absent from clip_index.parquet, e.g. {unknown:?}"),
            ));
        }
        for c in &mut clips {
            c.split = labels.get(&c.clip_id).cloned().flatten().unwrap_or_default();
        }
    }
    Ok(clips)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_expand_like_python_format() {
        let t = "camera/x/x.chunk_{chunk_id:04d}.zip";
        assert_eq!(expand_template(t, &[("chunk_id", TemplateValue::Int(7))]).unwrap(), "camera/x/x.chunk_0007.zip");
        assert_eq!(
            expand_template("{clip_id}.egomotion.parquet", &[("clip_id", TemplateValue::Str("ab-1"))]).unwrap(),
            "ab-1.egomotion.parquet"
        );
        assert_eq!(expand_template("{{a}}{n:3d}", &[("n", TemplateValue::Int(5))]).unwrap(), "{a}  5");
        assert!(expand_template("{nope}", &[]).is_err());
    }

    #[test]
    fn csv_with_quoted_json() {
        let text = "feature,directory,chunk_path,clip_files_in_zip\n\
                    egomotion,labels,labels/egomotion/egomotion.chunk_{chunk_id:04d}.zip,\"{\"\"egomotion\"\": \"\"{clip_id}.egomotion.parquet\"\"}\"\n\
                    camera_intrinsics,calibration,calibration/camera_intrinsics/camera_intrinsics.chunk_{chunk_id:04d}.parquet,\n";
        let f = Features::parse(text, "features.csv").unwrap();
        assert_eq!(f.chunk_file("egomotion", 3).unwrap(), "labels/egomotion/egomotion.chunk_0003.zip");
        assert_eq!(f.clip_files("egomotion", "c1").unwrap()["egomotion"], "c1.egomotion.parquet");
        assert!(f.get("camera_intrinsics").unwrap().clip_files_in_zip.is_none());
        assert!(f.clip_files("camera_intrinsics", "c1").is_err());
    }
}
