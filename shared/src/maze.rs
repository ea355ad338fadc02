//! Maze grids (D4RL layouts), their cell <-> world-coordinate conventions, and shortest paths.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// A cell of the grid, `(row, col)`, rows counted from the top as D4RL writes them.
pub type Cell = (usize, usize);

/// How grid cells map to world x/y. The two benchmark families disagree, so both are kept exact.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum CellFrame {
    /// D4RL AntMaze: `x = scale*col - scale*origin_col`, `y = scale*row - scale*origin_row`
    /// (the start cell sits at the origin).
    OriginAtCell { origin: Cell },
    /// gymnasium-robotics PointMaze / Maze2D: the grid is centred on the origin and y grows upward:
    /// `x = (col + 0.5)*scale - cols*scale/2`, `y = rows*scale/2 - (row + 0.5)*scale`.
    Centered,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Maze {
    pub name: String,
    /// `walls[row][col]` is true for a wall cell.
    pub walls: Vec<Vec<bool>>,
    /// Edge length of one cell in metres.
    pub scale: f64,
    pub frame: CellFrame,
}

/// D4RL's layouts, rows top to bottom, `1` = wall.
pub const UMAZE: &[&str] = &["11111", "10001", "11101", "10001", "11111"];
pub const MEDIUM: &[&str] = &["11111111", "10011001", "10010001", "11000111", "10010001", "10100101", "10001001", "11111111"];
pub const LARGE: &[&str] =
    &["111111111111", "100001000001", "101101010101", "100000010001", "101111011101", "100101000001", "110101010111", "100100010001", "111111111111"];

impl Maze {
    /// Parse rows of `0`/`1` characters. Fails on ragged rows, unknown characters or an open border.
    pub fn from_rows(name: &str, rows: &[&str], scale: f64, frame: CellFrame) -> Result<Self> {
        if rows.is_empty() {
            bail!("maze '{name}': no rows");
        }
        let cols = rows[0].len();
        let mut walls = Vec::with_capacity(rows.len());
        for (r, row) in rows.iter().enumerate() {
            if row.len() != cols {
                bail!("maze '{name}': row {r} has {} cells, row 0 has {cols}", row.len());
            }
            let parsed: Result<Vec<bool>> = row
                .chars()
                .map(|c| match c {
                    '1' | '#' => Ok(true),
                    '0' | '.' => Ok(false),
                    other => bail!("maze '{name}': row {r} has unknown cell '{other}' (use 0/1)"),
                })
                .collect();
            walls.push(parsed?);
        }
        let maze = Maze { name: name.to_string(), walls, scale, frame };
        for r in 0..maze.rows() {
            for c in 0..maze.cols() {
                let border = r == 0 || c == 0 || r + 1 == maze.rows() || c + 1 == maze.cols();
                if border && !maze.walls[r][c] {
                    bail!("maze '{name}': border cell ({r},{c}) is open; the maze must be closed");
                }
            }
        }
        if let CellFrame::OriginAtCell { origin } = frame {
            if !maze.is_free(origin) {
                bail!("maze '{name}': origin cell {origin:?} is a wall");
            }
        }
        Ok(maze)
    }

    pub fn rows(&self) -> usize {
        self.walls.len()
    }
    pub fn cols(&self) -> usize {
        self.walls[0].len()
    }

    pub fn is_free(&self, (r, c): Cell) -> bool {
        r < self.rows() && c < self.cols() && !self.walls[r][c]
    }

    pub fn free_cells(&self) -> Vec<Cell> {
        let mut out = Vec::new();
        for r in 0..self.rows() {
            for c in 0..self.cols() {
                if !self.walls[r][c] {
                    out.push((r, c));
                }
            }
        }
        out
    }

    pub fn wall_cells(&self) -> Vec<Cell> {
        let mut out = Vec::new();
        for r in 0..self.rows() {
            for c in 0..self.cols() {
                if self.walls[r][c] {
                    out.push((r, c));
                }
            }
        }
        out
    }

    /// World coordinates of a cell centre.
    pub fn cell_to_xy(&self, (r, c): Cell) -> [f64; 2] {
        let s = self.scale;
        match self.frame {
            CellFrame::OriginAtCell { origin } => [s * (c as f64 - origin.1 as f64), s * (r as f64 - origin.0 as f64)],
            CellFrame::Centered => [(c as f64 + 0.5) * s - self.cols() as f64 * s / 2.0, self.rows() as f64 * s / 2.0 - (r as f64 + 0.5) * s],
        }
    }

    /// The cell containing a world point (may be a wall, or outside the grid: `None`).
    pub fn xy_to_cell(&self, [x, y]: [f64; 2]) -> Option<Cell> {
        let s = self.scale;
        let (cf, rf) = match self.frame {
            CellFrame::OriginAtCell { origin } => (x / s + origin.1 as f64 + 0.5, y / s + origin.0 as f64 + 0.5),
            CellFrame::Centered => (x / s + self.cols() as f64 / 2.0, self.rows() as f64 / 2.0 - y / s),
        };
        if cf < 0.0 || rf < 0.0 {
            return None;
        }
        let (r, c) = (rf.floor() as usize, cf.floor() as usize);
        (r < self.rows() && c < self.cols()).then_some((r, c))
    }

    /// World-space bounding box `[xmin, xmax, ymin, ymax]` of the whole grid, walls included.
    pub fn extent(&self) -> [f64; 4] {
        let a = self.cell_to_xy((0, 0));
        let b = self.cell_to_xy((self.rows() - 1, self.cols() - 1));
        let h = self.scale / 2.0;
        [a[0].min(b[0]) - h, a[0].max(b[0]) + h, a[1].min(b[1]) - h, a[1].max(b[1]) + h]
    }

    /// Shortest 4-connected path of free cells from `from` to `to`, both included.
    pub fn shortest_path(&self, from: Cell, to: Cell) -> Option<Vec<Cell>> {
        if !self.is_free(from) || !self.is_free(to) {
            return None;
        }
        let (rows, cols) = (self.rows(), self.cols());
        let mut prev = vec![usize::MAX; rows * cols];
        let idx = |(r, c): Cell| r * cols + c;
        let mut queue = VecDeque::from([from]);
        prev[idx(from)] = idx(from);
        while let Some(cell) = queue.pop_front() {
            if cell == to {
                let mut path = vec![to];
                let mut cur = idx(to);
                while cur != idx(from) {
                    cur = prev[cur];
                    path.push((cur / cols, cur % cols));
                }
                path.reverse();
                return Some(path);
            }
            let (r, c) = cell;
            for next in [(r.wrapping_sub(1), c), (r + 1, c), (r, c.wrapping_sub(1)), (r, c + 1)] {
                if self.is_free(next) && prev[idx(next)] == usize::MAX {
                    prev[idx(next)] = idx(cell);
                    queue.push_back(next);
                }
            }
        }
        None
    }

    /// Every wall cell as a box `[xmin, xmax, ymin, ymax]`, grown by `clearance` on each side.
    pub fn wall_boxes(&self, clearance: f64) -> Vec<[f64; 4]> {
        let h = self.scale / 2.0 + clearance;
        self.wall_cells()
            .into_iter()
            .map(|cell| {
                let [cx, cy] = self.cell_to_xy(cell);
                [cx - h, cx + h, cy - h, cy + h]
            })
            .collect()
    }

    /// True if the straight segment a-b stays at least `clearance` away from every wall cell.
    pub fn segment_clear(&self, a: [f64; 2], b: [f64; 2], clearance: f64) -> bool {
        !self.wall_boxes(clearance).into_iter().any(|bx| segment_hits_box(a, b, bx))
    }
}

/// Liang-Barsky clip of a segment against an axis-aligned box `[xmin, xmax, ymin, ymax]`.
pub(crate) fn segment_hits_box(a: [f64; 2], b: [f64; 2], bx: [f64; 4]) -> bool {
    let d = [b[0] - a[0], b[1] - a[1]];
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [(-d[0], a[0] - bx[0]), (d[0], bx[1] - a[0]), (-d[1], a[1] - bx[2]), (d[1], bx[3] - a[1])] {
        if p == 0.0 {
            if q < 0.0 {
                return false;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
            if t0 > t1 {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn medium_ant() -> Maze {
        Maze::from_rows("medium", MEDIUM, 4.0, CellFrame::OriginAtCell { origin: (1, 1) }).unwrap()
    }

    #[test]
    fn d4rl_antmaze_coordinates() {
        let m = medium_ant();
        assert_eq!(m.cell_to_xy((1, 1)), [0.0, 0.0]);
        assert_eq!(m.cell_to_xy((6, 6)), [20.0, 20.0]);
        assert_eq!(m.xy_to_cell([20.4, 19.2]), Some((6, 6)));
        assert_eq!(m.xy_to_cell([1.9, -1.9]), Some((1, 1)));
        assert_eq!(m.xy_to_cell([2.1, 0.0]), Some((1, 2)));
    }

    #[test]
    fn pointmaze_coordinates_are_centered_with_y_up() {
        let m = Maze::from_rows("medium", MEDIUM, 1.0, CellFrame::Centered).unwrap();
        assert_eq!(m.cell_to_xy((1, 1)), [-2.5, 2.5]);
        assert_eq!(m.cell_to_xy((6, 6)), [2.5, -2.5]);
        assert_eq!(m.xy_to_cell([2.5, -2.5]), Some((6, 6)));
        assert_eq!(m.extent(), [-4.0, 4.0, -4.0, 4.0]);
    }

    #[test]
    fn shortest_path_is_connected_and_avoids_walls() {
        let m = medium_ant();
        let p = m.shortest_path((1, 1), (6, 6)).unwrap();
        assert_eq!(p.first(), Some(&(1, 1)));
        assert_eq!(p.last(), Some(&(6, 6)));
        for w in p.windows(2) {
            let d = w[0].0.abs_diff(w[1].0) + w[0].1.abs_diff(w[1].1);
            assert_eq!(d, 1);
            assert!(m.is_free(w[1]));
        }
        assert!(m.shortest_path((1, 1), (0, 0)).is_none());
    }

    #[test]
    fn every_free_cell_is_reachable_in_the_d4rl_layouts() {
        for (rows, origin) in [(UMAZE, (1, 1)), (MEDIUM, (1, 1)), (LARGE, (1, 1))] {
            let m = Maze::from_rows("m", rows, 4.0, CellFrame::OriginAtCell { origin }).unwrap();
            for c in m.free_cells() {
                assert!(m.shortest_path(origin, c).is_some(), "{c:?} unreachable");
            }
        }
    }

    #[test]
    fn malformed_grids_are_rejected_with_reasons() {
        let e = Maze::from_rows("x", &["111", "10"], 1.0, CellFrame::Centered).unwrap_err();
        assert!(e.to_string().contains("row 1 has 2 cells"), "{e}");
        let e = Maze::from_rows("x", &["111", "102", "111"], 1.0, CellFrame::Centered).unwrap_err();
        assert!(e.to_string().contains("unknown cell '2'"), "{e}");
        let e = Maze::from_rows("x", &["111", "100", "111"], 1.0, CellFrame::Centered).unwrap_err();
        assert!(e.to_string().contains("border cell"), "{e}");
    }

    #[test]
    fn segment_clearance() {
        let m = medium_ant();
        assert!(m.segment_clear([0.0, 0.0], [4.0, 0.0], 0.5));
        // (1,3) is a wall: the segment from (1,2) to (1,4) crosses it.
        assert!(!m.segment_clear([4.0, 0.0], [12.0, 0.0], 0.0));
    }
}
