//! The scripted expert: to the task's block, grasp, through one of the two gaps (chosen at
//! random per episode: the demonstrations' two modes), to the bin's centre, release.

use crate::world::{dist, Bin, BlockState, Side, World, GAPS, MAX_STEP, WALL_Y};

/// Distance below and above the wall of the waypoints that line up with a gap.
const GAP_APPROACH: f64 = 0.06;
/// Ticks the expert holds still with the gripper closed after grasping.
const GRASP_TICKS: usize = 2;
/// A waypoint counts as reached within this distance (actions are f32).
const REACHED: f64 = 1e-4;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach,
    Grasp(usize),
    Carry(usize),
    Release,
}

/// The expert of one episode.
#[derive(Debug, Clone)]
pub struct Expert {
    pub route: Side,
    phase: Phase,
}

/// The waypoints from the gap `route` to `bin`: below the gap, above it, the bin's centre.
pub fn carry_waypoints(route: Side, bin: Bin) -> [(f64, f64); 3] {
    let (g0, g1) = GAPS[route.index()];
    let gx = 0.5 * (g0 + g1);
    let (x0, y0, x1, y1) = bin.rect();
    [(gx, WALL_Y.1 + GAP_APPROACH), (gx, WALL_Y.0 - GAP_APPROACH), (0.5 * (x0 + x1), 0.5 * (y0 + y1))]
}

fn toward(from: (f64, f64), to: (f64, f64)) -> (f64, f64) {
    let d = dist(from, to);
    if d <= MAX_STEP {
        to
    } else {
        let s = MAX_STEP / d;
        (from.0 + (to.0 - from.0) * s, from.1 + (to.1 - from.1) * s)
    }
}

impl Expert {
    pub fn new(route: Side) -> Self {
        Self { route, phase: Phase::Approach }
    }

    /// The next action `(x, y, grip)` for the world as it is.
    pub fn act(&mut self, w: &World) -> [f32; 3] {
        let g = w.gripper;
        let target_block = w.task.block().index();
        loop {
            match self.phase {
                Phase::Approach => {
                    let BlockState::Table(bx, by) = w.blocks[target_block] else {
                        self.phase = Phase::Carry(0);
                        continue;
                    };
                    if dist(g, (bx, by)) > REACHED {
                        let p = toward(g, (bx, by));
                        return [p.0 as f32, p.1 as f32, 0.0];
                    }
                    self.phase = Phase::Grasp(0);
                }
                Phase::Grasp(n) if n < GRASP_TICKS => {
                    self.phase = Phase::Grasp(n + 1);
                    return [g.0 as f32, g.1 as f32, 1.0];
                }
                Phase::Grasp(_) => self.phase = Phase::Carry(0),
                Phase::Carry(i) => {
                    let wps = carry_waypoints(self.route, w.task.bin);
                    let Some(&wp) = wps.get(i) else {
                        self.phase = Phase::Release;
                        continue;
                    };
                    if dist(g, wp) > REACHED {
                        let p = toward(g, wp);
                        return [p.0 as f32, p.1 as f32, 1.0];
                    }
                    self.phase = Phase::Carry(i + 1);
                }
                Phase::Release => return [g.0 as f32, g.1 as f32, 0.0],
            }
        }
    }
}
