//! How much each expert is used on a task's training windows (`state.json`'s
//! `activation`, the report's activation figure, DMPEL's pruning): DMPEL's mean clean
//! coefficient per expert under the kept router, L2M's share of windows retrieving
//! each modulator under the kept keys.

use crate::learn::policy::SUBMODULES;

/// Sums per expert of every sub-module, over windows.
pub struct Activation {
    sizes: Vec<usize>,
    /// Where each sub-module's experts start in `total`.
    offsets: Vec<usize>,
    total: Vec<f64>,
    count: usize,
}

impl Activation {
    /// For libraries of `sizes` experts per sub-module.
    pub fn new(sizes: &[usize]) -> Self {
        let width: usize = sizes.iter().sum();
        let offsets = sizes.iter().scan(0, |a, &n| Some(std::mem::replace(a, *a + n))).collect();
        Activation { sizes: sizes.to_vec(), offsets, total: vec![0f64; width.max(1)], count: 0 }
    }

    /// One window's coefficients, concatenated per sub-module (the libraries' sizes).
    pub fn add_coefficients(&mut self, c: &[f32]) {
        for (acc, x) in self.total.iter_mut().zip(c) {
            *acc += *x as f64;
        }
        self.count += 1;
    }

    /// One window that chose expert `j` in every sub-module that has one.
    pub fn add_choice(&mut self, j: usize) {
        for g in (0..SUBMODULES.len()).filter(|&g| self.sizes[g] > j) {
            self.total[self.offsets[g] + j] += 1.0;
        }
        self.count += 1;
    }

    /// The experts of sub-module `group` that some window used.
    pub fn used(&self, group: usize) -> Vec<usize> {
        (0..self.sizes[group]).filter(|&j| self.total[self.offsets[group] + j] > 0.0).collect()
    }

    /// Mean per sub-module and expert over the windows added.
    pub fn means(&self) -> Vec<Vec<f64>> {
        (0..SUBMODULES.len())
            .map(|g| {
                (0..self.sizes[g])
                    .map(|j| self.total.get(self.offsets[g] + j).copied().unwrap_or(0.0) / self.count.max(1) as f64)
                    .collect()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn means_are_per_window_and_choices_count_in_every_library_that_has_the_expert() {
        let mut a = Activation::new(&[2, 1, 0, 0, 0, 0]);
        a.add_coefficients(&[1.0, 0.0, 0.5]);
        a.add_choice(1);
        assert_eq!(a.means(), vec![vec![0.5, 0.5], vec![0.25], vec![], vec![], vec![], vec![]]);
        assert_eq!((a.used(0), a.used(1)), (vec![0, 1], vec![0]));
    }
}
