//! What the image tower returns as its embedding (`vision_config.readout`), and the
//! patch-grid pooling behind it, which the probe's tapped-token features share.

use serde::{Deserialize, Serialize};

/// What the image tower returns as its embedding (`vision_config.readout`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Readout {
    /// The class token after `post_layernorm` (HF's `pooler_output`): D values.
    #[default]
    Class,
    /// The class token and the patch tokens average-pooled to G×G cells, each after
    /// `post_layernorm`, concatenated: (G² + 1)·D values that keep the spatial layout
    /// (`grid:G`; G = the patch grid's side keeps every patch token).
    Grid(usize),
}

impl Readout {
    pub fn is_class(&self) -> bool {
        *self == Readout::Class
    }

    /// `class` or `grid:G` (G ≥ 1).
    pub fn parse(s: &str) -> Result<Readout, String> {
        match s {
            "class" => Ok(Readout::Class),
            _ => match s.strip_prefix("grid:").map(str::parse::<usize>) {
                Some(Ok(g)) if g > 0 => Ok(Readout::Grid(g)),
                _ => Err(format!("readout `{s}` is neither `class` nor `grid:G` (G ≥ 1)")),
            },
        }
    }

    pub fn name(&self) -> String {
        match self {
            Readout::Class => "class".into(),
            Readout::Grid(g) => format!("grid:{g}"),
        }
    }

    /// Tokens in the embedding: 1, or G² + 1.
    pub fn tokens(&self) -> usize {
        match self {
            Readout::Class => 1,
            Readout::Grid(g) => g * g + 1,
        }
    }

    /// (tokens, g² + 1), row-major: row 0 picks the class token, row 1 + k averages the
    /// patch tokens of cell k of a row-major `g`×`g` patch grid.
    pub(crate) fn pool_matrix(&self, g: usize) -> Result<Vec<f32>, String> {
        let n = g * g + 1;
        let mut m = vec![0f32; self.tokens() * n];
        m[0] = 1.0;
        if let Readout::Grid(cells) = *self {
            let pool = GridPool::new(n, cells)?;
            for (p, &k) in pool.cell.iter().enumerate() {
                m[(1 + k) * n + 1 + p] = 1.0 / pool.count[k] as f32;
            }
        }
        Ok(m)
    }
}

impl From<Readout> for String {
    fn from(r: Readout) -> String {
        r.name()
    }
}

impl TryFrom<String> for Readout {
    type Error = String;
    fn try_from(s: String) -> Result<Readout, String> {
        Readout::parse(&s)
    }
}

/// Average pooling of a token sequence (the class token first, then a square patch grid
/// in row-major order) to the class token and `cells`×`cells` cell means.
pub struct GridPool {
    /// Per patch: its cell (row-major).
    cell: Vec<usize>,
    /// Patches per cell.
    count: Vec<usize>,
}

impl GridPool {
    /// For `n` tokens (1 + side²) and `cells` ≤ side.
    pub fn new(n: usize, cells: usize) -> Result<GridPool, String> {
        let patches = n.checked_sub(1).filter(|&p| p > 0).ok_or("no patch tokens")?;
        let side = (patches as f64).sqrt().round() as usize;
        if side * side != patches {
            return Err(format!("{patches} patch tokens are not a square grid"));
        }
        if cells == 0 || cells > side {
            return Err(format!("{cells}×{cells} cells: finer than the {side}×{side} patch grid"));
        }
        let cell: Vec<usize> =
            (0..patches).map(|p| (p / side * cells / side) * cells + (p % side) * cells / side).collect();
        let mut count = vec![0usize; cells * cells];
        cell.iter().for_each(|&k| count[k] += 1);
        Ok(GridPool { cell, count })
    }

    /// Values per token of width `d` after pooling: (cells² + 1)·d.
    pub fn width(&self, d: usize) -> usize {
        (self.count.len() + 1) * d
    }

    /// Appends the pooled `tokens` (n × d, row-major) to `out`.
    pub fn pool_into(&self, tokens: &[f32], d: usize, out: &mut Vec<f32>) {
        let start = out.len();
        out.extend_from_slice(&tokens[..d]);
        out.resize(start + self.width(d), 0.0);
        let cells = &mut out[start + d..];
        for (p, &k) in self.cell.iter().enumerate() {
            let t = &tokens[(1 + p) * d..(2 + p) * d];
            cells[k * d..(k + 1) * d].iter_mut().zip(t).for_each(|(a, b)| *a += b);
        }
        for (k, &m) in self.count.iter().enumerate() {
            cells[k * d..(k + 1) * d].iter_mut().for_each(|a| *a /= m as f32);
        }
    }
}
