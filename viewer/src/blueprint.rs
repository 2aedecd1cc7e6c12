//! The layout a viewer opens a recording with: one tab per thing a user
//! comes to look at, each showing data on open. The entity paths are
//! [`crate::record`]'s.
//!
//! The layout is written as blueprint entities of its own (containers,
//! views and their properties) rather than with `rerun::blueprint`'s
//! builders, which in 0.36 set no view property: the 3D views here need
//! their eye (a tracked robot, a framed set of prompt poses), the plots
//! their legends.
//!
//! Every tab works on the one timeline the time panel opens on, `step`:
//! rollouts at their step (1 … L), the reverse chain at step −k (−N … 0,
//! it runs before the episode's first step), latency samples at the step
//! the run was at.

use std::hash::{BuildHasher, Hasher};

use pd_protocol::Hop;
use pd_sim::{Robot, Suite};
use rerun::RecordingStream;
use rerun::external::re_log_types::{BlueprintActivationCommand, RecordingId};
use rerun::external::re_sdk_types::blueprint::archetypes as bp;
use rerun::external::re_sdk_types::blueprint::components as bpc;
use rerun::external::re_sdk_types::{AsComponents, SerializedComponentBatch, datatypes};

use crate::Result;
use crate::record::{self, PoseLayout};

/// The timeline every tab is laid out on, and the time panel opens on.
pub const TIMELINE: &str = "step";

/// At most this many environments get views of their own (a 3D view that
/// follows the robot, its actions); the rest are in the recording only.
pub const MAX_ENV_VIEWS: usize = 8;

/// The names of the top-level tabs, left to right (every run has all three).
pub const TABS: [&str; 3] = ["Rollouts", "Denoising", "Latency"];

/// What a run publishes, as far as the layout goes.
#[derive(Debug, Clone)]
pub struct RunLayout {
    pub suite: Suite,
    /// The task of each environment.
    pub tasks: Vec<usize>,
    /// The prompt service publishes denoise frames (the diffuser backend).
    pub denoising: bool,
    /// The run has latency samples on (`[telemetry] latency = true`).
    pub latency: bool,
}

/// A container or a view.
#[derive(Debug)]
pub enum Node {
    Container(Container),
    View(View),
}

#[derive(Debug)]
pub struct Container {
    kind: bpc::ContainerKind,
    name: Option<String>,
    children: Vec<Node>,
    /// Row shares of a vertical container, column shares of a horizontal one.
    shares: Option<Vec<f32>>,
    grid_columns: Option<u32>,
}

#[derive(Debug)]
pub struct View {
    /// The viewer's class identifier: "3D", "TimeSeries", "BarChart", …
    pub class: &'static str,
    pub name: String,
    pub origin: String,
    /// Property archetype name (e.g. `EyeControls3D`) → its components.
    properties: Vec<(&'static str, Vec<SerializedComponentBatch>)>,
}

impl View {
    fn new(class: &'static str, name: impl Into<String>, origin: impl Into<String>) -> View {
        View {
            class,
            name: name.into(),
            origin: origin.into(),
            properties: Vec::new(),
        }
    }

    fn with(mut self, name: &'static str, property: &dyn AsComponents) -> View {
        self.properties
            .push((name, property.as_serialized_batches()));
        self
    }

    /// A plot whose legend is hidden (its lines are named, shown on hover).
    fn without_legend(self) -> View {
        self.with("PlotLegend", &bp::PlotLegend::new().with_visible(false))
    }

    /// A plot whose legend sits in a corner.
    fn legend_at(self, corner: bpc::Corner2D) -> View {
        self.with("PlotLegend", &bp::PlotLegend::new().with_corner(corner))
    }
}

fn container(kind: bpc::ContainerKind, children: Vec<Node>) -> Container {
    Container {
        kind,
        name: None,
        children,
        shares: None,
        grid_columns: None,
    }
}

fn horizontal(children: Vec<Node>) -> Container {
    container(bpc::ContainerKind::Horizontal, children)
}

fn vertical(children: Vec<Node>) -> Container {
    container(bpc::ContainerKind::Vertical, children)
}

fn tabs(children: Vec<Node>) -> Container {
    container(bpc::ContainerKind::Tabs, children)
}

impl Container {
    fn named(mut self, name: &str) -> Container {
        self.name = Some(name.to_string());
        self
    }

    fn shares(mut self, shares: Vec<f32>) -> Container {
        self.shares = Some(shares);
        self
    }
}

impl From<Container> for Node {
    fn from(c: Container) -> Node {
        Node::Container(c)
    }
}

impl From<View> for Node {
    fn from(v: View) -> Node {
        Node::View(v)
    }
}

/// A whole layout: its tabs, and the time panel on [`TIMELINE`].
#[derive(Debug)]
pub struct Layout {
    pub root: Node,
}

impl Layout {
    /// Every view, depth first.
    pub fn views(&self) -> Vec<&View> {
        fn walk<'a>(node: &'a Node, out: &mut Vec<&'a View>) {
            match node {
                Node::View(v) => out.push(v),
                Node::Container(c) => c.children.iter().for_each(|n| walk(n, out)),
            }
        }
        let mut out = Vec::new();
        walk(&self.root, &mut out);
        out
    }

    /// Sends the layout to `stream` as its blueprint, active at once (as
    /// `RecordingStreamBuilder::with_blueprint` does): first in a file.
    pub fn send(&self, stream: &RecordingStream, application_id: &'static str) -> Result<()> {
        let (rec, storage) = rerun::RecordingStreamBuilder::new(application_id)
            .recording_id(RecordingId::random())
            .blueprint()
            .memory()?;
        // How the viewer tells blueprint data: everything at blueprint time 0.
        rec.set_time_sequence("blueprint", 0);
        let mut ids = Ids::default();
        let root = log_node(&rec, &self.root, &mut ids)?;
        rec.log(
            "viewport",
            &bp::ViewportBlueprint::new()
                .with_root_container(bpc::RootContainer(root.datatype()))
                .with_auto_layout(false)
                .with_auto_views(false),
        )?;
        rec.log(
            "blueprint_panel",
            &bp::PanelBlueprint::new().with_state(bpc::PanelState::Collapsed),
        )?;
        rec.log(
            "selection_panel",
            &bp::PanelBlueprint::new().with_state(bpc::PanelState::Collapsed),
        )?;
        rec.log(
            "time_panel",
            &bp::TimePanelBlueprint::new()
                .with_timeline(bpc::TimelineName::from(TIMELINE))
                .with_state(bpc::PanelState::Collapsed),
        )?;
        let messages = storage.take();
        let Some(blueprint_id) = messages.first().map(|m| m.store_id().clone()) else {
            return Ok(());
        };
        stream.send_blueprint(
            messages,
            BlueprintActivationCommand {
                blueprint_id,
                make_active: true,
                make_default: true,
            },
        );
        Ok(())
    }
}

/// Unique ids for the layout's containers and views (random: two
/// recordings' layouts never share one).
#[derive(Default)]
struct Ids(u64);

#[derive(Clone, Copy)]
struct Id([u8; 16]);

impl Id {
    fn datatype(self) -> datatypes::Uuid {
        datatypes::Uuid { bytes: self.0 }
    }
}

impl std::fmt::Display for Id {
    /// The hyphenated form the viewer names containers and views by.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (i, b) in self.0.iter().enumerate() {
            if matches!(i, 4 | 6 | 8 | 10) {
                f.write_str("-")?;
            }
            write!(f, "{b:02x}")?;
        }
        Ok(())
    }
}

impl Ids {
    fn next(&mut self) -> Id {
        self.0 += 1;
        let mut bytes = [0u8; 16];
        for (half, chunk) in bytes.chunks_exact_mut(8).enumerate() {
            let mut h = std::collections::hash_map::RandomState::new().build_hasher();
            h.write_u64(self.0);
            h.write_usize(half);
            chunk.copy_from_slice(&h.finish().to_le_bytes());
        }
        // A version-4, variant-1 UUID, as uuid::Uuid::new_v4 makes.
        bytes[6] = (bytes[6] & 0x0f) | 0x40;
        bytes[8] = (bytes[8] & 0x3f) | 0x80;
        Id(bytes)
    }
}

/// Logs `node` and everything under it; returns its id.
fn log_node(rec: &RecordingStream, node: &Node, ids: &mut Ids) -> Result<Id> {
    let id = ids.next();
    match node {
        Node::View(v) => {
            let path = format!("view/{id}");
            rec.log(
                format!("{path}/ViewContents"),
                &bp::ViewContents::new([bpc::QueryExpression::from("$origin/**")]),
            )?;
            rec.log(
                path.clone(),
                &bp::ViewBlueprint::new(bpc::ViewClass::from(v.class))
                    .with_display_name(v.name.as_str())
                    .with_space_origin(v.origin.as_str()),
            )?;
            for (name, batches) in &v.properties {
                rec.log_serialized_batches(format!("{path}/{name}"), false, batches.clone())?;
            }
        }
        Node::Container(c) => {
            let mut children = Vec::new();
            for child in &c.children {
                let child_id = log_node(rec, child, ids)?;
                let kind = if matches!(child, Node::View(_)) {
                    "view"
                } else {
                    "container"
                };
                children.push(bpc::IncludedContent::from(format!("{kind}/{child_id}")));
            }
            let mut arch = bp::ContainerBlueprint::new(c.kind).with_contents(children);
            if let Some(name) = &c.name {
                arch = arch.with_display_name(name.as_str());
            }
            if let Some(shares) = &c.shares {
                arch = match c.kind {
                    bpc::ContainerKind::Vertical => {
                        arch.with_row_shares(shares.iter().map(|&s| bpc::RowShare::from(s)))
                    }
                    _ => arch.with_col_shares(shares.iter().map(|&s| bpc::ColumnShare::from(s))),
                };
            }
            if let Some(columns) = c.grid_columns {
                arch = arch.with_grid_columns(bpc::GridColumns::from(columns));
            }
            rec.log(format!("container/{id}"), &arch)?;
        }
    }
    Ok(id)
}

/// How environment `env` running `task` is named in titles and legends.
pub fn env_label(env: usize, task: usize) -> String {
    format!("env {env} · task {task}")
}

/// The layout for `run`: Rollouts, Denoising and Latency.
pub fn default_blueprint(run: &RunLayout) -> Layout {
    let root = tabs(vec![
        rollouts_tab(run).named(TABS[0]).into(),
        denoising_tab(run).named(TABS[1]).into(),
        latency_tab(run).named(TABS[2]).into(),
    ]);
    Layout { root: root.into() }
}

/// A 3D view of each environment (following the robot where it travels),
/// its actions under it, then the returns, rewards, the return of each
/// task and the episode log.
fn rollouts_tab(run: &RunLayout) -> Container {
    let shown: Vec<(usize, usize)> = run
        .tasks
        .iter()
        .copied()
        .enumerate()
        .take(MAX_ENV_VIEWS)
        .collect();
    let travels = matches!(run.suite.info().robot, Robot::Cheetah | Robot::Ant);
    let bodies = shown
        .iter()
        .map(|&(env, task)| {
            let view = View::new(
                "3D",
                env_label(env, task),
                format!("/{}", record::env_path(env as u32)),
            );
            if travels {
                // The eye looks at the robot from its side, a little from
                // the front and above; tracking keeps the direction and
                // moves with the follow ring, whose size sets the distance.
                view.with(
                    "EyeControls3D",
                    &bp::EyeControls3D::new()
                        .with_position([0.9, -2.2, 1.1])
                        .with_look_target([0.0, 0.0, 0.25])
                        .with_eye_up([0.0, 0.0, 1.0])
                        .with_tracking_entity(format!("/{}", record::follow_path(env as u32))),
                )
            } else {
                view
            }
            .into()
        })
        .collect();
    let actions = shown
        .iter()
        .map(|&(env, task)| {
            View::new(
                "TimeSeries",
                format!("{}: actions", env_label(env, task)),
                format!("/rollout_action/env{env:02}"),
            )
            .without_legend()
            .into()
        })
        .collect();
    let summary = horizontal(vec![
        View::new("TimeSeries", "Return so far", "/rollout_return")
            .legend_at(bpc::Corner2D::LeftBottom)
            .into(),
        View::new("TimeSeries", "Reward", "/rollout_reward")
            .without_legend()
            .into(),
        View::new(
            "BarChart",
            "Return per task (bar at the task; so far, at the end the episode's)",
            format!("/{}", record::RETURN_PER_TASK),
        )
        .without_legend()
        .into(),
        View::new("TextLog", "Episodes", "/episodes/log").into(),
    ])
    .shares(vec![1.0, 1.0, 1.0, 1.3]);
    vertical(vec![
        horizontal(bodies).into(),
        horizontal(actions).into(),
        summary.into(),
    ])
    .shares(vec![3.0, 1.4, 2.0])
}

/// Per task: the prompt's poses, x^k beside x̂⁰, framed so every pose is
/// in view; under them its reward and action tokens over the chain and
/// the tensor x^k. A run without denoise frames says so.
fn denoising_tab(run: &RunLayout) -> Container {
    if !run.denoising {
        return vertical(vec![
            View::new(
                "TextDocument",
                "Denoising",
                format!("/{}", record::NOTE_DENOISING),
            )
            .into(),
        ]);
    }
    let tasks = record::distinct_tasks(&run.tasks);
    let layout = PoseLayout::for_suite(run.suite);
    let poses = tasks
        .iter()
        .map(|&task| {
            let (position, target) = layout.eye();
            View::new(
                "3D",
                format!("task {task}: x^k (left) and x̂⁰ (right)"),
                format!("/denoise/task{task:03}"),
            )
            .with(
                "EyeControls3D",
                &bp::EyeControls3D::new()
                    .with_position(position)
                    .with_look_target(target)
                    .with_eye_up([0.0, 0.0, 1.0]),
            )
            .with("LineGrid3D", &bp::LineGrid3D::new().with_visible(false))
            .into()
        })
        .collect();
    let tokens = tasks
        .iter()
        .map(|&task| {
            tabs(vec![
                View::new(
                    "TimeSeries",
                    format!("task {task}: reward tokens, x^k (thick) and x̂⁰"),
                    format!("/denoise_reward/task{task:03}"),
                )
                .without_legend()
                .into(),
                View::new(
                    "TimeSeries",
                    format!("task {task}: action tokens, x^k"),
                    format!("/denoise_action/task{task:03}"),
                )
                .without_legend()
                .into(),
                View::new(
                    "Tensor",
                    format!("task {task}: x^k"),
                    format!("/denoise_tokens/task{task:03}"),
                )
                .into(),
            ])
            .into()
        })
        .collect();
    vertical(vec![horizontal(poses).into(), horizontal(tokens).into()]).shares(vec![3.0, 1.5])
}

/// Per hop: its samples over the run, and their histogram. A run without
/// latency samples says how to get them.
fn latency_tab(run: &RunLayout) -> Container {
    if !run.latency {
        return vertical(vec![
            View::new(
                "TextDocument",
                "Latency",
                format!("/{}", record::NOTE_LATENCY),
            )
            .into(),
        ]);
    }
    let cells = Hop::ALL
        .iter()
        .map(|&hop| {
            let slug = record::hop_slug(hop);
            horizontal(vec![
                View::new(
                    "TimeSeries",
                    format!("{} (µs)", hop.name()),
                    format!("/latency/{slug}"),
                )
                .without_legend()
                .into(),
                View::new(
                    "BarChart",
                    format!("{}: samples per bin, x = 10·log10 µs", hop.name()),
                    format!("/latency_histogram/{slug}"),
                )
                .without_legend()
                .into(),
            ])
            .into()
        })
        .collect();
    let mut grid = container(bpc::ContainerKind::Grid, cells);
    grid.grid_columns = Some(2);
    grid
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_hyphenated_version_4_uuids() {
        let mut ids = Ids::default();
        let (a, b) = (ids.next().to_string(), ids.next().to_string());
        assert_ne!(a, b);
        assert_eq!(a.len(), 36);
        assert_eq!(
            a.split('-').map(str::len).collect::<Vec<_>>(),
            vec![8, 4, 4, 4, 12]
        );
        assert_eq!(&a[14..15], "4", "{a}");
    }

    #[test]
    fn a_run_without_denoising_or_latency_gets_notes_in_those_tabs() {
        let run = RunLayout {
            suite: Suite::AntDir,
            tasks: vec![6, 17],
            denoising: false,
            latency: false,
        };
        let layout = default_blueprint(&run);
        let origins: Vec<&str> = layout.views().iter().map(|v| v.origin.as_str()).collect();
        assert!(origins.contains(&"/notes/denoising"), "{origins:?}");
        assert!(origins.contains(&"/notes/latency"), "{origins:?}");
        assert!(origins.contains(&"/rollout/env01"), "{origins:?}");
        assert!(
            !origins.iter().any(|o| o.starts_with("/denoise")),
            "{origins:?}"
        );
    }
}
