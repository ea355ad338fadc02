//! Shortest-path distances through a maze's free space ("maze distance"), for score targets that
//! see walls: the straight-line distance to a goal behind a wall rewards standing in front of the
//! wall, and a planner that follows it stops there.
//!
//! The free space is sampled on a grid of `subdivisions` x `subdivisions` squares per maze cell,
//! and all pairwise shortest paths between square centres (8-connected, never cutting a wall
//! corner) are computed once. A query between two points that see each other is their straight
//! distance, which is exact; otherwise it is the path from the first point to its square's
//! centre, along the grid to the second point's square, and to the second point. Grid paths run
//! at most about 8% longer than the true shortest ones, and the estimate can jump by up to a
//! square's diagonal where the line of sight breaks.

use crate::maze::{segment_hits_box, Cell, Maze};
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::sync::Arc;

/// What a `Geodesic` is built from; what checkpoints store.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeodesicSpec {
    pub maze: Maze,
    pub subdivisions: usize,
}

/// All-pairs grid distances over a maze's free space. Cloning shares the table.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(into = "GeodesicSpec", try_from = "GeodesicSpec")]
pub struct Geodesic {
    spec: GeodesicSpec,
    table: Arc<Table>,
}

#[derive(Debug)]
struct Table {
    /// Square edge length in metres.
    step: f64,
    /// Sign of world y per grid row (+1 where rows grow with y, as in AntMaze).
    row_dir: f64,
    /// Grid square (row-major over rows*sub x cols*sub) -> node, or `u32::MAX` inside a wall.
    node_of: Vec<u32>,
    /// World position of each node's square centre.
    centres: Vec<[f64; 2]>,
    /// `dist[a * n + b]`: grid path length between nodes a and b.
    dist: Vec<f32>,
    /// `Maze::wall_boxes(0.0)`, kept so that line-of-sight tests do not rebuild them per query.
    walls: Vec<[f64; 4]>,
}

impl PartialEq for Geodesic {
    fn eq(&self, other: &Self) -> bool {
        self.spec == other.spec
    }
}

impl From<Geodesic> for GeodesicSpec {
    fn from(g: Geodesic) -> Self {
        g.spec
    }
}

impl TryFrom<GeodesicSpec> for Geodesic {
    type Error = anyhow::Error;
    fn try_from(spec: GeodesicSpec) -> Result<Self> {
        Geodesic::new(spec.maze, spec.subdivisions)
    }
}

#[derive(PartialEq)]
struct Frontier(f64, u32);
impl Eq for Frontier {}
impl PartialOrd for Frontier {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Frontier {
    // Reversed: BinaryHeap is a max-heap and Dijkstra wants the nearest first.
    fn cmp(&self, other: &Self) -> Ordering {
        other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
    }
}

impl Geodesic {
    /// Squares per cell edge used by the training code: 1 m squares on AntMaze's 4 m cells.
    pub const DEFAULT_SUBDIVISIONS: usize = 4;

    pub fn new(maze: Maze, subdivisions: usize) -> Result<Self> {
        if !(1..=16).contains(&subdivisions) {
            bail!("maze '{}': {subdivisions} grid squares per cell edge (use 1 to 16)", maze.name);
        }
        if maze.free_cells().is_empty() {
            bail!("maze '{}' has no free cell", maze.name);
        }
        let sub = subdivisions;
        let (gr, gc) = (maze.rows() * sub, maze.cols() * sub);
        let step = maze.scale / sub as f64;
        let row_dir = if maze.rows() > 1 && maze.cell_to_xy((1, 0))[1] < maze.cell_to_xy((0, 0))[1] { -1.0 } else { 1.0 };
        let mut node_of = vec![u32::MAX; gr * gc];
        let mut centres = Vec::new();
        for r in 0..gr {
            for c in 0..gc {
                let cell: Cell = (r / sub, c / sub);
                if maze.is_free(cell) {
                    let [cx, cy] = maze.cell_to_xy(cell);
                    let off = |i: usize| ((i % sub) as f64 + 0.5) * step - maze.scale / 2.0;
                    node_of[r * gc + c] = centres.len() as u32;
                    centres.push([cx + off(c), cy + row_dir * off(r)]);
                }
            }
        }
        let n = centres.len();
        // Neighbours of each node: 4 sides, and diagonals whose two side squares are both free.
        let free =
            |r: isize, c: isize| r >= 0 && c >= 0 && (r as usize) < gr && (c as usize) < gc && node_of[r as usize * gc + c as usize] != u32::MAX;
        let mut adj: Vec<Vec<(u32, f64)>> = vec![Vec::new(); n];
        for r in 0..gr as isize {
            for c in 0..gc as isize {
                if !free(r, c) {
                    continue;
                }
                let a = node_of[r as usize * gc + c as usize] as usize;
                for (dr, dc) in [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)] {
                    let (nr, nc) = (r + dr, c + dc);
                    let diagonal = dr != 0 && dc != 0;
                    if free(nr, nc) && (!diagonal || (free(r + dr, c) && free(r, c + dc))) {
                        let len = if diagonal { step * std::f64::consts::SQRT_2 } else { step };
                        adj[a].push((node_of[nr as usize * gc + nc as usize], len));
                    }
                }
            }
        }
        let mut dist = vec![f32::INFINITY; n * n];
        let mut best = vec![f64::INFINITY; n];
        let mut heap = BinaryHeap::new();
        for src in 0..n {
            best.fill(f64::INFINITY);
            best[src] = 0.0;
            heap.push(Frontier(0.0, src as u32));
            while let Some(Frontier(d, v)) = heap.pop() {
                if d > best[v as usize] {
                    continue;
                }
                for &(w, len) in &adj[v as usize] {
                    let nd = d + len;
                    if nd < best[w as usize] {
                        best[w as usize] = nd;
                        heap.push(Frontier(nd, w));
                    }
                }
            }
            for (o, b) in dist[src * n..(src + 1) * n].iter_mut().zip(&best) {
                *o = *b as f32;
            }
        }
        let walls = maze.wall_boxes(0.0);
        Ok(Geodesic { spec: GeodesicSpec { maze, subdivisions }, table: Arc::new(Table { step, row_dir, node_of, centres, dist, walls }) })
    }

    pub fn maze(&self) -> &Maze {
        &self.spec.maze
    }

    /// The node whose square holds `p`; for a point inside a wall or outside the grid, the
    /// nearest square centre.
    fn node(&self, p: [f64; 2]) -> usize {
        let (t, m) = (&*self.table, &self.spec.maze);
        let sub = self.spec.subdivisions;
        if let Some(cell) = m.xy_to_cell(p) {
            let [cx, cy] = m.cell_to_xy(cell);
            let idx = |v: f64| (((v + m.scale / 2.0) / t.step).floor().max(0.0) as usize).min(sub - 1);
            let (r, c) = (cell.0 * sub + idx(t.row_dir * (p[1] - cy)), cell.1 * sub + idx(p[0] - cx));
            let node = t.node_of[r * m.cols() * sub + c];
            if node != u32::MAX {
                return node as usize;
            }
        }
        let d2 = |c: &[f64; 2]| (c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2);
        (0..t.centres.len()).min_by(|&a, &b| d2(&t.centres[a]).total_cmp(&d2(&t.centres[b]))).expect("a maze with a free cell has nodes")
    }

    /// Maze distance between two points, in metres; never less than the straight distance.
    pub fn distance(&self, p: [f64; 2], g: [f64; 2]) -> f64 {
        let t = &*self.table;
        let straight = (p[0] - g[0]).hypot(p[1] - g[1]);
        if !t.walls.iter().any(|&b| segment_hits_box(p, g, b)) {
            return straight;
        }
        let (a, b) = (self.node(p), self.node(g));
        let (ca, cb) = (t.centres[a], t.centres[b]);
        let via = (p[0] - ca[0]).hypot(p[1] - ca[1]) + t.dist[a * t.centres.len() + b] as f64 + (g[0] - cb[0]).hypot(g[1] - cb[1]);
        via.max(straight)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maze::{CellFrame, MEDIUM, UMAZE};

    fn umaze_ant() -> Geodesic {
        Geodesic::new(Maze::from_rows("umaze", UMAZE, 4.0, CellFrame::OriginAtCell { origin: (1, 1) }).unwrap(), 4).unwrap()
    }

    #[test]
    fn straight_where_the_points_see_each_other() {
        let g = umaze_ant();
        assert!((g.distance([0.0, 0.0], [8.0, 0.0]) - 8.0).abs() < 1e-9);
        assert!((g.distance([0.3, -0.4], [0.0, 0.0]) - 0.5).abs() < 1e-9);
    }

    #[test]
    fn around_the_wall_of_the_u() {
        // UMAZE: the bottom row (1,1)-(1,3) and top row (3,1)-(3,3) are joined by (2,3) only.
        // From (1,1) to (3,1), 8 m apart in a straight line, the shortest way round touches the
        // wall's corners (6,2) and (6,6): 6.32 + 4 + 6.32 = 16.65 m; the path between cell
        // centres is 24 m.
        let g = umaze_ant();
        let d = g.distance([0.0, 0.0], [0.0, 8.0]);
        assert!(d > 16.65 && d < 24.0, "{d}");
        // Symmetric up to the grid's discretisation.
        assert!((g.distance([0.0, 8.0], [0.0, 0.0]) - d).abs() < 1e-6);
    }

    #[test]
    fn pointmaze_frame_with_y_up() {
        let m = Maze::from_rows("umaze", UMAZE, 1.0, CellFrame::Centered).unwrap();
        let g = Geodesic::new(m.clone(), 4).unwrap();
        let (a, b) = (m.cell_to_xy((1, 1)), m.cell_to_xy((3, 1)));
        let d = g.distance(a, b);
        assert!(d > 16.65 / 4.0 && d < 6.0, "{d}");
    }

    #[test]
    fn medium_start_to_goal_is_the_corridor_length() {
        let m = Maze::from_rows("medium", MEDIUM, 4.0, CellFrame::OriginAtCell { origin: (1, 1) }).unwrap();
        let cells = m.shortest_path((1, 1), (6, 6)).unwrap();
        let g = Geodesic::new(m.clone(), 4).unwrap();
        let d = g.distance(m.cell_to_xy((1, 1)), m.cell_to_xy((6, 6)));
        // The cell path (4 m per move) bounds the shortest path from above; the straight line
        // (28.3 m) from below.
        let cell_path = 4.0 * (cells.len() - 1) as f64;
        assert!(d > 28.3 && d <= cell_path * 1.001, "{d} vs {cell_path}");
        // A point inside a wall is measured from the nearest free square, not rejected.
        assert!(g.distance([4.0, 8.0], [20.0, 20.0]).is_finite());
    }

    #[test]
    fn checkpoints_store_the_spec_and_rebuild_the_table() {
        let g = umaze_ant();
        let json = serde_json::to_string(&g).unwrap();
        let back: Geodesic = serde_json::from_str(&json).unwrap();
        assert_eq!(back, g);
        assert_eq!(back.distance([0.0, 0.0], [0.0, 8.0]), g.distance([0.0, 0.0], [0.0, 8.0]));
        let bad = json.replace("\"subdivisions\":4", "\"subdivisions\":0");
        let e = serde_json::from_str::<Geodesic>(&bad).unwrap_err();
        assert!(e.to_string().contains("grid squares per cell edge"), "{e}");
    }
}
