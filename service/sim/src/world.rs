//! The table, its objects and their dynamics. Units: the table is `TABLE_W` x `TABLE_H`
//! (1 x 0.75, the camera's 640 x 480 at 640 pixels a unit); x grows to the right, y grows
//! down (towards the robot), as image rows do.

use crate::rng::Rng;

pub const TABLE_W: f64 = 1.0;
pub const TABLE_H: f64 = 0.75;
/// The wall's band across the table, between the blocks (below) and the bins (above).
pub const WALL_Y: (f64, f64) = (0.35, 0.40);
/// The two gaps in the wall, `(x_min, x_max)`: left and right.
pub const GAPS: [(f64, f64); 2] = [(0.15, 0.30), (0.70, 0.85)];
/// Collision radius of the gripper (with or without a block): it must keep this far from
/// the wall.
pub const GRIPPER_RADIUS: f64 = 0.035;
/// Largest distance the gripper moves in one tick (the speed limit).
pub const MAX_STEP: f64 = 0.03;
/// A closing gripper takes the nearest free block whose centre is within this distance.
pub const GRASP_RADIUS: f64 = 0.04;
/// Half the side of a block.
pub const BLOCK_HALF: f64 = 0.035;
/// The six bins in a row along the far edge, `(x_min, y_min, x_max, y_max)`, in the order of
/// [`Bin::ALL`]: 0.13 wide, 0.03 apart.
pub const BINS: [(f64, f64, f64, f64); 6] = [
    (0.025, 0.07, 0.155, 0.23),
    (0.185, 0.07, 0.315, 0.23),
    (0.345, 0.07, 0.475, 0.23),
    (0.505, 0.07, 0.635, 0.23),
    (0.665, 0.07, 0.795, 0.23),
    (0.825, 0.07, 0.955, 0.23),
];
/// Where blocks start: three of these five slots (centres), in any order.
pub const SLOTS: [(f64, f64); 5] = [(0.14, 0.58), (0.32, 0.58), (0.50, 0.58), (0.68, 0.58), (0.86, 0.58)];
/// Each block's start is its slot's centre moved by up to this much in x and in y.
pub const SLOT_JITTER: f64 = 0.02;
/// Where the gripper starts, open: below the middle slot.
pub const GRIPPER_START: (f64, f64) = (0.5, 0.72);
/// Episode length limit in ticks.
pub const MAX_TICKS: usize = 150;

/// The blocks, by colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Colour {
    Red,
    Green,
    Blue,
}

impl Colour {
    pub const ALL: [Colour; 3] = [Colour::Red, Colour::Green, Colour::Blue];

    pub fn name(self) -> &'static str {
        match self {
            Colour::Red => "red",
            Colour::Green => "green",
            Colour::Blue => "blue",
        }
    }

    /// Its place in `ALL`: the index of its block in a scene.
    pub fn index(self) -> usize {
        match self {
            Colour::Red => 0,
            Colour::Green => 1,
            Colour::Blue => 2,
        }
    }
}

/// One of the two gaps in the wall (an expert's route), or a side of the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }

    pub fn index(self) -> usize {
        match self {
            Side::Left => 0,
            Side::Right => 1,
        }
    }
}

/// The bins, named by the colour of their rims, left to right.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Bin {
    Yellow,
    Orange,
    Purple,
    Cyan,
    Pink,
    Brown,
}

impl Bin {
    pub const ALL: [Bin; 6] = [Bin::Yellow, Bin::Orange, Bin::Purple, Bin::Cyan, Bin::Pink, Bin::Brown];

    pub fn name(self) -> &'static str {
        match self {
            Bin::Yellow => "yellow",
            Bin::Orange => "orange",
            Bin::Purple => "purple",
            Bin::Cyan => "cyan",
            Bin::Pink => "pink",
            Bin::Brown => "brown",
        }
    }

    /// Its place in `ALL` and in `BINS`.
    pub fn index(self) -> usize {
        match self {
            Bin::Yellow => 0,
            Bin::Orange => 1,
            Bin::Purple => 2,
            Bin::Cyan => 3,
            Bin::Pink => 4,
            Bin::Brown => 5,
        }
    }

    /// `(x_min, y_min, x_max, y_max)`.
    pub fn rect(self) -> (f64, f64, f64, f64) {
        BINS[self.index()]
    }
}

/// The block every task moves. The green and blue blocks are distractors: the camera must
/// tell the red one from them.
pub const TARGET: Colour = Colour::Red;

/// A task: put the red block in one of the six bins. Every task starts from the same scene
/// for a seed; only the instruction tells them apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Task {
    pub bin: Bin,
}

impl Task {
    /// The six tasks, in a fixed order (their index is the task id everywhere).
    pub fn all() -> Vec<Task> {
        Bin::ALL.map(|bin| Task { bin }).to_vec()
    }

    /// Its place in [`Task::all`] (the task id).
    pub fn index(&self) -> usize {
        self.bin.index()
    }

    /// The block it moves.
    pub fn block(&self) -> Colour {
        TARGET
    }

    pub fn instruction(&self) -> String {
        format!("put the {} block in the {} bin", self.block().name(), self.bin.name())
    }

    /// Parse a list like `all` or `0,3,5` (task indices) into tasks.
    pub fn parse_list(s: &str) -> Result<Vec<Task>, String> {
        let all = Task::all();
        if s == "all" {
            return Ok(all);
        }
        s.split(',')
            .map(|p| {
                p.trim()
                    .parse::<usize>()
                    .ok()
                    .and_then(|i| all.get(i).copied())
                    .ok_or_else(|| format!("task '{p}': expected 'all' or indices 0..{}", all.len() - 1))
            })
            .collect()
    }
}

/// Where a block is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BlockState {
    /// On the table, centre at `(x, y)`.
    Table(f64, f64),
    /// In the gripper.
    Held,
    /// Released inside a bin, centre at `(x, y)`.
    InBin(Bin, f64, f64),
}

/// The initial scene of a seed: which slot each block starts in (60 arrangements), each
/// jittered. The gripper starts at `GRIPPER_START`. It does not depend on the task.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub blocks: [(f64, f64); 3],
    pub gripper: (f64, f64),
}

impl Scene {
    pub fn from_seed(seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let mut free: Vec<usize> = (0..SLOTS.len()).collect();
        let blocks = [(); 3].map(|_| {
            let (x, y) = SLOTS[free.remove((rng.next_u64() % free.len() as u64) as usize)];
            (x + rng.range(-SLOT_JITTER, SLOT_JITTER), y + rng.range(-SLOT_JITTER, SLOT_JITTER))
        });
        Self { blocks, gripper: GRIPPER_START }
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Outcome {
    /// The task's block is in the task's bin.
    Success,
    /// The gripper touched the wall.
    Collision,
    /// A block went into the wrong bin, or the wrong block into a bin.
    WrongPlacement,
    /// `MAX_TICKS` passed.
    Timeout,
}

impl Outcome {
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Collision => "collision",
            Outcome::WrongPlacement => "wrong_placement",
            Outcome::Timeout => "timeout",
        }
    }
}

/// An action the world could not take: not three finite numbers.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("bad action {0:?}: expected three finite numbers (x, y, grip)")]
pub struct BadAction(pub Vec<f32>);

/// Where the arm's controller takes the gripper at `from` in one tick of `action`: towards
/// `(x, y)` (clamped to the table) by at most `MAX_STEP`.
fn reach(from: (f64, f64), action: &[f32]) -> (f64, f64) {
    let target = ((action[0] as f64).clamp(0.0, TABLE_W), (action[1] as f64).clamp(0.0, TABLE_H));
    let (dx, dy) = (target.0 - from.0, target.1 - from.1);
    let len = dx.hypot(dy);
    let s = if len > MAX_STEP { MAX_STEP / len } else { 1.0 };
    (from.0 + dx * s, from.1 + dy * s)
}

/// The proprio the robot will read after running `rows` (actions of three values) from
/// `proprio`, by the arm's own controller alone: what a robot can forecast of itself without
/// the world (walls and blocks do not enter; a wall ends the episode anyway).
pub fn forecast_proprio(proprio: [f32; 3], rows: &[&[f32]]) -> [f32; 3] {
    let mut at = (proprio[0] as f64, proprio[1] as f64);
    let mut closed = proprio[2];
    for r in rows.iter().filter(|r| r.len() == 3 && r.iter().all(|v| v.is_finite())) {
        at = reach(at, r);
        closed = if r[2] > 0.5 { 1.0 } else { 0.0 };
    }
    [at.0 as f32, at.1 as f32, closed]
}

/// The world of one episode.
#[derive(Debug, Clone)]
pub struct World {
    pub task: Task,
    pub gripper: (f64, f64),
    pub closed: bool,
    pub blocks: [BlockState; 3],
    pub tick: usize,
    pub outcome: Option<Outcome>,
}

impl World {
    pub fn new(scene: &Scene, task: Task) -> Self {
        Self {
            task,
            gripper: scene.gripper,
            closed: false,
            blocks: scene.blocks.map(|(x, y)| BlockState::Table(x, y)),
            tick: 0,
            outcome: None,
        }
    }

    /// The robot's proprio: gripper x, y and 1 when closed.
    pub fn proprio(&self) -> [f32; 3] {
        [self.gripper.0 as f32, self.gripper.1 as f32, if self.closed { 1.0 } else { 0.0 }]
    }

    pub fn held(&self) -> Option<usize> {
        self.blocks.iter().position(|b| *b == BlockState::Held)
    }

    pub fn done(&self) -> bool {
        self.outcome.is_some()
    }

    /// Take one action `(x, y, grip)`: move towards `(x, y)` by at most `MAX_STEP` (the
    /// target clamped to the table), then close the gripper when `grip > 0.5` or open it.
    /// Returns the outcome once the episode has ended; an ended world ignores actions.
    pub fn step(&mut self, action: &[f32]) -> Result<Option<Outcome>, BadAction> {
        if action.len() != 3 || action.iter().any(|v| !v.is_finite()) {
            return Err(BadAction(action.to_vec()));
        }
        if self.outcome.is_some() {
            return Ok(self.outcome);
        }
        let next = reach(self.gripper, action);
        if swept_hits_wall(self.gripper, next) {
            self.gripper = next;
            return Ok(self.end(Outcome::Collision));
        }
        self.gripper = next;
        let close = action[2] > 0.5;
        if close && !self.closed {
            self.grasp();
        } else if !close && self.closed {
            if let Some(o) = self.release() {
                return Ok(self.end(o));
            }
        }
        self.closed = close;
        self.tick += 1;
        if self.tick >= MAX_TICKS {
            return Ok(self.end(Outcome::Timeout));
        }
        Ok(None)
    }

    fn end(&mut self, o: Outcome) -> Option<Outcome> {
        self.outcome = Some(o);
        Some(o)
    }

    fn grasp(&mut self) {
        let g = self.gripper;
        let nearest = self
            .blocks
            .iter()
            .enumerate()
            .filter_map(|(i, b)| match *b {
                BlockState::Table(x, y) => Some((i, dist(g, (x, y)))),
                _ => None,
            })
            .filter(|&(_, d)| d <= GRASP_RADIUS)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, _)) = nearest {
            self.blocks[i] = BlockState::Held;
        }
    }

    /// Open the gripper: the held block lands where the gripper is, in a bin when its
    /// centre is inside one. Returns the outcome that placement decides.
    fn release(&mut self) -> Option<Outcome> {
        let i = self.held()?;
        let (x, y) = self.gripper;
        let bin = Bin::ALL.into_iter().find(|b| {
            let (x0, y0, x1, y1) = b.rect();
            (x0..=x1).contains(&x) && (y0..=y1).contains(&y)
        });
        match bin {
            Some(bin) => {
                self.blocks[i] = BlockState::InBin(bin, x, y);
                if i == self.task.block().index() && bin == self.task.bin {
                    Some(Outcome::Success)
                } else {
                    Some(Outcome::WrongPlacement)
                }
            }
            None => {
                self.blocks[i] = BlockState::Table(x, y);
                None
            }
        }
    }
}

pub fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// The wall's solid parts, `(x_min, y_min, x_max, y_max)`.
pub fn wall_segments() -> [(f64, f64, f64, f64); 3] {
    let (y0, y1) = WALL_Y;
    [(0.0, y0, GAPS[0].0, y1), (GAPS[0].1, y0, GAPS[1].0, y1), (GAPS[1].1, y0, TABLE_W, y1)]
}

fn point_hits_wall(p: (f64, f64)) -> bool {
    wall_segments().iter().any(|&(x0, y0, x1, y1)| {
        let cx = p.0.clamp(x0, x1);
        let cy = p.1.clamp(y0, y1);
        (p.0 - cx).hypot(p.1 - cy) < GRIPPER_RADIUS
    })
}

/// Whether the gripper's disc touches the wall anywhere on the segment `a -> b` (checked
/// every 2.5 mm, well under the wall's 5 cm thickness).
pub fn swept_hits_wall(a: (f64, f64), b: (f64, f64)) -> bool {
    let n = (dist(a, b) / 0.0025).ceil().max(1.0) as usize;
    (0..=n).any(|k| {
        let t = k as f64 / n as f64;
        point_hits_wall((a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t))
    })
}
