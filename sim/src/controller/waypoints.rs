//! Waypoints from the cell-level shortest path, cut short by line of sight so the agent heads for
//! the farthest path cell it can reach in a straight line with the required wall clearance.

use crate::maze::{Cell, Maze};

#[derive(Clone, Debug)]
pub struct WaypointFollower {
    pub maze: Maze,
    /// Minimum distance between the straight line to a waypoint and any wall (metres).
    pub clearance: f64,
}

impl WaypointFollower {
    pub fn new(maze: Maze, clearance: f64) -> Self {
        WaypointFollower { maze, clearance }
    }

    /// The free cell the agent is in, or the nearest free cell when noise has put it over a wall.
    fn current_cell(&self, xy: [f64; 2]) -> Cell {
        if let Some(c) = self.maze.xy_to_cell(xy).filter(|&c| self.maze.is_free(c)) {
            return c;
        }
        let dist = |c: &Cell| {
            let p = self.maze.cell_to_xy(*c);
            (p[0] - xy[0]).powi(2) + (p[1] - xy[1]).powi(2)
        };
        self.maze.free_cells().into_iter().min_by(|a, b| dist(a).total_cmp(&dist(b))).expect("a maze has free cells")
    }

    /// The point to head for now on the way from `xy` to `goal`.
    pub fn target(&self, xy: [f64; 2], goal: [f64; 2]) -> [f64; 2] {
        let from = self.current_cell(xy);
        let to = self.current_cell(goal);
        let path = self.maze.shortest_path(from, to).unwrap_or_else(|| vec![from]);
        if self.maze.segment_clear(xy, goal, self.clearance) || path.len() == 1 {
            return goal;
        }
        // Farthest path cell in straight sight; at least the next one.
        for cell in path.iter().skip(1).rev() {
            let p = self.maze.cell_to_xy(*cell);
            if self.maze.segment_clear(xy, p, self.clearance) {
                return p;
            }
        }
        self.maze.cell_to_xy(path[1])
    }

    /// Unit vector from `xy` towards `target(xy, goal)`: what both ant controllers steer by.
    pub fn direction(&self, xy: [f64; 2], goal: [f64; 2]) -> [f64; 2] {
        let t = self.target(xy, goal);
        let (dx, dy) = (t[0] - xy[0], t[1] - xy[1]);
        let n = (dx * dx + dy * dy).sqrt().max(1e-9);
        [dx / n, dy / n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::maze::{CellFrame, MEDIUM};

    #[test]
    fn targets_skip_ahead_but_never_through_walls() {
        let m = Maze::from_rows("medium", MEDIUM, 4.0, CellFrame::OriginAtCell { origin: (1, 1) }).unwrap();
        let f = WaypointFollower::new(m.clone(), 0.5);
        let t = f.target([0.0, 0.0], [20.0, 20.0]);
        assert!(m.segment_clear([0.0, 0.0], t, 0.5));
        assert_ne!(t, [0.0, 0.0]);
        // In the goal's cell the target is the goal itself.
        assert_eq!(f.target([19.0, 19.5], [20.3, 20.2]), [20.3, 20.2]);
    }
}
