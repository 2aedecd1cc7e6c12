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
/// of each component read as numbers (Scalars), 3D positions, text, or
/// counted (everything else).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Row {
    pub times: BTreeMap<String, i64>,
    /// Component → its values, for components of 64-bit floats (Scalars, bar charts).
    pub scalars: BTreeMap<String, Vec<f64>>,
    /// Component → its values, for components of three 32-bit floats (positions, vectors).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub positions: BTreeMap<String, Vec<[f32; 3]>>,
    /// Component → its values, for text components (names, labels, entity paths).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub strings: BTreeMap<String, Vec<String>>,
    /// Component → how many instances the row has of it (every component).
    pub instances: BTreeMap<String, usize>,
}

/// Everything logged to one entity.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Entity {
    pub rows: Vec<Row>,
    pub static_rows: usize,
    /// The last static row, its components merged over the earlier ones'.
    #[serde(skip)]
    pub static_row: Option<Row>,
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

    /// The rows on `timeline` with their time there, sorted by time (the
    /// order of logging among equal times).
    pub fn rows_on(&self, timeline: &str) -> Vec<(i64, &Row)> {
        let mut out: Vec<(i64, &Row)> = self
            .rows
            .iter()
            .filter_map(|r| Some((*r.times.get(timeline)?, r)))
            .collect();
        out.sort_by_key(|(t, _)| *t);
        out
    }

    /// The last row logged at or before `time` on `timeline` (what the
    /// viewer shows there), else the last static one.
    pub fn latest_at(&self, timeline: &str, time: i64) -> Option<&Row> {
        self.rows_on(timeline)
            .into_iter()
            .rev()
            .find(|(t, _)| *t <= time)
            .map(|(_, r)| r)
            .or(self.static_row.as_ref())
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

/// Adds what `chunk` logs to `entities`.
fn add(entities: &mut BTreeMap<String, Entity>, chunk: &Chunk) {
    use rerun::external::arrow::datatypes::DataType;
    let entity = entities
        .entry(
            chunk
                .entity_path()
                .to_string()
                .trim_start_matches('/')
                .to_string(),
        )
        .or_default();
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
        for (&row, span) in valid_rows
            .iter()
            .zip(chunk.iter_component_offsets(component))
        {
            rows[row].instances.insert(name.clone(), span.len);
        }
        match array.values().data_type() {
            DataType::Float64 => {
                for (&row, v) in valid_rows.iter().zip(chunk.iter_slices::<f64>(component)) {
                    rows[row].scalars.insert(name.clone(), v.to_vec());
                }
            }
            DataType::FixedSizeList(field, 3) if field.data_type() == &DataType::Float32 => {
                for (&row, v) in valid_rows
                    .iter()
                    .zip(chunk.iter_slices::<[f32; 3]>(component))
                {
                    rows[row].positions.insert(name.clone(), v.to_vec());
                }
            }
            DataType::Utf8 => {
                for (&row, v) in valid_rows
                    .iter()
                    .zip(chunk.iter_slices::<String>(component))
                {
                    rows[row]
                        .strings
                        .insert(name.clone(), v.iter().map(|s| s.to_string()).collect());
                }
            }
            _ => {}
        }
    }
    if chunk.is_static() {
        entity.static_rows += rows.len();
        let merged = entity.static_row.get_or_insert_with(Row::default);
        for row in rows {
            merged.scalars.extend(row.scalars);
            merged.positions.extend(row.positions);
            merged.strings.extend(row.strings);
            merged.instances.extend(row.instances);
        }
        return;
    }
    entity.rows.extend(rows);
}

/// A decoded recording.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Recording {
    pub path: PathBuf,
    /// Entity path (without the leading `/`) → what was logged to it.
    pub entities: BTreeMap<String, Entity>,
    /// Whether the file carries a blueprint (the default layout).
    pub has_blueprint: bool,
    /// The blueprint's entities (`view/<id>`, `container/<id>`, `time_panel`, …).
    #[serde(skip)]
    pub blueprint: BTreeMap<String, Entity>,
}

/// A view of the recording's blueprint, as the viewer reads it.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct BlueprintView {
    /// `3D`, `TimeSeries`, `BarChart`, `TextLog`, `TextDocument`, `Tensor`.
    pub class: String,
    pub name: String,
    /// The view's origin, with its leading `/`.
    pub origin: String,
    /// The entity its eye follows (3D views).
    pub tracking: Option<String>,
    /// Its eye's position and look target (3D views that set them).
    pub eye: Option<([f32; 3], [f32; 3])>,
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
            let chunk = Chunk::from_arrow_msg(&arrow).map_err(|e| decode(e.to_string()))?;
            if store.kind() == StoreKind::Blueprint {
                recording.has_blueprint = true;
                add(&mut recording.blueprint, &chunk);
            } else {
                add(&mut recording.entities, &chunk);
            }
        }
        Ok(recording)
    }

    pub fn entity(&self, path: &str) -> Option<&Entity> {
        self.entities.get(path)
    }

    /// The first and last time anything is logged at on `timeline`.
    pub fn range(&self, timeline: &str) -> Option<(i64, i64)> {
        let times = self
            .entities
            .values()
            .flat_map(|e| e.rows.iter())
            .filter_map(|r| r.times.get(timeline).copied());
        times.fold(None, |range, t| match range {
            None => Some((t, t)),
            Some((lo, hi)) => Some((lo.min(t), hi.max(t))),
        })
    }

    /// Every timeline anything is logged on.
    pub fn timelines(&self) -> Vec<String> {
        let all: BTreeSet<&str> = self.entities.values().flat_map(|e| e.timelines()).collect();
        all.into_iter().map(str::to_string).collect()
    }

    /// The timeline the blueprint's time panel opens on.
    pub fn blueprint_timeline(&self) -> Option<String> {
        self.blueprint
            .get("time_panel")?
            .rows
            .iter()
            .rev()
            .find_map(|r| {
                r.strings
                    .get("TimePanelBlueprint:timeline")?
                    .first()
                    .cloned()
            })
    }

    /// The blueprint's views (in the order of their ids, which says
    /// nothing of the layout).
    pub fn blueprint_views(&self) -> Vec<BlueprintView> {
        let text = |entity: &Entity, component: &str| -> Option<String> {
            entity
                .rows
                .iter()
                .rev()
                .find_map(|r| r.strings.get(component)?.first().cloned())
        };
        let position = |entity: &Entity, component: &str| -> Option<[f32; 3]> {
            entity
                .rows
                .iter()
                .rev()
                .find_map(|r| r.positions.get(component)?.first().copied())
        };
        self.blueprint
            .iter()
            .filter(|(path, _)| path.starts_with("view/") && path.matches('/').count() == 1)
            .filter_map(|(path, view)| {
                let eye = self.blueprint.get(&format!("{path}/EyeControls3D"));
                Some(BlueprintView {
                    class: text(view, "ViewBlueprint:class_identifier")?,
                    name: text(view, "ViewBlueprint:display_name").unwrap_or_default(),
                    origin: text(view, "ViewBlueprint:space_origin")?,
                    tracking: eye.and_then(|e| text(e, "EyeControls3D:tracking_entity")),
                    eye: eye.and_then(|e| {
                        Some((
                            position(e, "EyeControls3D:position")?,
                            position(e, "EyeControls3D:look_target")?,
                        ))
                    }),
                })
            })
            .collect()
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
