//! Reading an `.rrd` recording back, with rerun's own decoder: which
//! entities it holds, on which timelines, and the numbers logged to them.

use std::collections::{BTreeMap, BTreeSet};
use std::io::BufReader;
use std::path::{Path, PathBuf};

use re_log_encoding::DecoderApp;
use rerun::ComponentIdentifier;
use rerun::external::arrow::array::Array;
use rerun::external::re_log_types::{LogMsg, StoreKind};
use rerun::log::Chunk;
use serde::Serialize;

use crate::{Result, ViewerError};

/// One logged row of an entity: its time on each timeline, and the values
/// of each component read as numbers (Scalars) or counted (everything else).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Row {
    pub times: BTreeMap<String, i64>,
    /// Component → its values, for components of 64-bit floats (Scalars).
    pub scalars: BTreeMap<String, Vec<f64>>,
    /// Component → how many instances the row has of it (points, strips, text).
    pub instances: BTreeMap<String, usize>,
}

/// Everything logged to one entity, outside of blueprints.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Entity {
    pub rows: Vec<Row>,
    pub static_rows: usize,
}

impl Entity {
    pub fn timelines(&self) -> BTreeSet<&str> {
        self.rows
            .iter()
            .flat_map(|r| r.times.keys().map(String::as_str))
            .collect()
    }

    pub fn components(&self) -> BTreeSet<&str> {
        self.rows
            .iter()
            .flat_map(|r| {
                r.scalars
                    .keys()
                    .chain(r.instances.keys())
                    .map(String::as_str)
            })
            .collect()
    }

    /// (time on `timeline`, the row's Scalars), sorted by time.
    pub fn scalars_on(&self, timeline: &str) -> Vec<(i64, Vec<f64>)> {
        let mut out: Vec<(i64, Vec<f64>)> = self
            .rows
            .iter()
            .filter_map(|r| Some((*r.times.get(timeline)?, r.scalars.get(SCALARS)?.clone())))
            .collect();
        out.sort_by_key(|(t, _)| *t);
        out
    }
}

/// The component every `Scalars` value is stored under.
pub const SCALARS: &str = "Scalars:scalars";

/// A decoded recording.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Recording {
    pub path: PathBuf,
    /// Entity path (without the leading `/`) → what was logged to it.
    pub entities: BTreeMap<String, Entity>,
    /// Whether the file carries a blueprint (the default layout).
    pub has_blueprint: bool,
}

impl Recording {
    pub fn read(path: &Path) -> Result<Recording> {
        let decode = |detail: String| ViewerError::Decode {
            path: path.to_path_buf(),
            detail,
        };
        let file = std::fs::File::open(path).map_err(|source| ViewerError::File {
            path: path.to_path_buf(),
            action: "opening the recording",
            source,
        })?;
        let mut recording = Recording {
            path: path.to_path_buf(),
            ..Recording::default()
        };
        for message in
            DecoderApp::decode_eager(BufReader::new(file)).map_err(|e| decode(e.to_string()))?
        {
            let LogMsg::ArrowMsg(store, arrow) = message.map_err(|e| decode(e.to_string()))? else {
                continue;
            };
            if store.kind() == StoreKind::Blueprint {
                recording.has_blueprint = true;
                continue;
            }
            let chunk = Chunk::from_arrow_msg(&arrow).map_err(|e| decode(e.to_string()))?;
            recording.add(&chunk);
        }
        Ok(recording)
    }

    fn add(&mut self, chunk: &Chunk) {
        let entity = self
            .entities
            .entry(
                chunk
                    .entity_path()
                    .to_string()
                    .trim_start_matches('/')
                    .to_string(),
            )
            .or_default();
        if chunk.is_static() {
            entity.static_rows += chunk.num_rows();
            return;
        }
        let mut rows: Vec<Row> = (0..chunk.num_rows())
            .map(|i| Row {
                times: chunk
                    .timelines()
                    .iter()
                    .map(|(name, column)| (name.to_string(), column.times_raw()[i]))
                    .collect(),
                ..Row::default()
            })
            .collect();
        let components: Vec<ComponentIdentifier> =
            chunk.component_descriptors().map(|d| d.component).collect();
        for component in components {
            let Some(array) = chunk.components().get_array(component) else {
                continue;
            };
            let nulls = array.nulls().cloned();
            let valid_rows: Vec<usize> = (0..chunk.num_rows())
                .filter(|&i| nulls.as_ref().is_none_or(|n| n.is_valid(i)))
                .collect();
            let name = component.to_string();
            let values: Vec<&[f64]> = chunk.iter_slices::<f64>(component).collect();
            if values.len() == valid_rows.len()
                && array.values().data_type()
                    == &rerun::external::arrow::datatypes::DataType::Float64
            {
                for (&row, v) in valid_rows.iter().zip(values) {
                    rows[row].scalars.insert(name.clone(), v.to_vec());
                }
            } else {
                for (&row, span) in valid_rows
                    .iter()
                    .zip(chunk.iter_component_offsets(component))
                {
                    rows[row].instances.insert(name.clone(), span.len);
                }
            }
        }
        entity.rows.extend(rows);
    }

    pub fn entity(&self, path: &str) -> Option<&Entity> {
        self.entities.get(path)
    }

    /// Entity paths under `prefix/`.
    pub fn under<'a>(
        &'a self,
        prefix: &'a str,
    ) -> impl Iterator<Item = (&'a str, &'a Entity)> + 'a {
        self.entities
            .iter()
            .filter(move |(p, _)| p.starts_with(prefix) && p[prefix.len()..].starts_with('/'))
            .map(|(p, e)| (p.as_str(), e))
    }

    /// One line per entity: its path, rows, timelines and components.
    pub fn summary(&self) -> String {
        use std::fmt::Write;
        let mut out = format!(
            "{}: {} entities{}\n",
            self.path.display(),
            self.entities.len(),
            if self.has_blueprint {
                ", with a blueprint"
            } else {
                ""
            }
        );
        for (path, entity) in &self.entities {
            let timelines: Vec<&str> = entity
                .timelines()
                .into_iter()
                .filter(|t| !t.starts_with("log_"))
                .collect();
            let _ = writeln!(
                out,
                "  {path}: {} rows{} on [{}]: {}",
                entity.rows.len(),
                if entity.static_rows > 0 {
                    format!(" + {} static", entity.static_rows)
                } else {
                    String::new()
                },
                timelines.join(", "),
                entity
                    .components()
                    .into_iter()
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        out
    }
}
