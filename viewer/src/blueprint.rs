//! The layout a viewer opens a recording with: one tab per thing a user
//! comes to look at. The entity paths are [`crate::record`]'s.

use rerun::blueprint::components::PanelState;
use rerun::blueprint::{
    BarChartView, Blueprint, BlueprintPanel, ContainerLike, Horizontal, SelectionPanel,
    Spatial3DView, Tabs, TensorView, TextLogView, TimePanel, TimeSeriesView, Vertical,
};

/// For a run whose environments run `tasks`: Rollouts (bodies in 3D beside
/// rewards, returns and the episode log),
/// Denoising (the prompt poses in 3D beside the token series and the
/// prompt tensor), Latency (per-hop series beside their histograms); the
/// side panels folded away and the `step` timeline selected.
pub fn default_blueprint(tasks: &[usize]) -> Blueprint {
    // A tensor view shows one tensor: one tab per task.
    let tensors: Vec<ContainerLike> = crate::record::distinct_tasks(tasks)
        .iter()
        .map(|t| {
            TensorView::new(format!("Prompt tensor x^k, task {t}"))
                .with_origin(format!("/denoise_tokens/task{t:03}"))
                .into()
        })
        .collect();
    let rollouts: ContainerLike = Horizontal::new([
        Spatial3DView::new("Rollouts")
            .with_origin("/rollout")
            .into(),
        Vertical::new([
            TimeSeriesView::new("Return so far")
                .with_origin("/rollout_return")
                .into(),
            TimeSeriesView::new("Reward")
                .with_origin("/rollout_reward")
                .into(),
            TimeSeriesView::new("Episode returns per task")
                .with_origin("/episodes/returns")
                .into(),
            TextLogView::new("Episodes")
                .with_origin("/episodes/log")
                .into(),
        ])
        .into(),
    ])
    .with_name("Rollouts")
    .into();
    let denoising: ContainerLike = Horizontal::new([
        Spatial3DView::new("Prompt poses")
            .with_origin("/denoise")
            .into(),
        Vertical::new([
            TimeSeriesView::new("Reward tokens over the chain")
                .with_origin("/denoise_reward")
                .into(),
            TimeSeriesView::new("Action tokens over the chain")
                .with_origin("/denoise_action")
                .into(),
            Tabs::new(tensors).into(),
        ])
        .into(),
    ])
    .with_name("Denoising")
    .into();
    let latency: ContainerLike = Horizontal::new([
        TimeSeriesView::new("Latency per hop (µs)")
            .with_origin("/latency")
            .into(),
        BarChartView::new("Latency histograms (count per bin)")
            .with_origin("/latency_histogram")
            .into(),
    ])
    .with_name("Latency")
    .into();
    Blueprint::new(Tabs::new([rollouts, denoising, latency]))
        .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
        .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
        .with_time_panel(TimePanel::new().with_timeline("step"))
}
