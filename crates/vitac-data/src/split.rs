//! Seeded, reproducible dataset splits: stratified random, held-out objects
//! (the papers test on objects never seen in training) and k-fold.

use std::collections::BTreeMap;

use crate::rng::Rng;

/// Indices into an episode list.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Split {
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    pub test: Vec<usize>,
}

/// Groups indices by key, in key order, each group shuffled by `rng`.
fn groups<K: Ord + Clone>(keys: &[K], rng: &mut Rng) -> Vec<Vec<usize>> {
    let mut by: BTreeMap<K, Vec<usize>> = BTreeMap::new();
    for (i, k) in keys.iter().enumerate() {
        by.entry(k.clone()).or_default().push(i);
    }
    by.into_values()
        .map(|mut g| {
            rng.shuffle(&mut g);
            g
        })
        .collect()
}

/// Splits so that each label keeps its share in train, val and test.
/// `val` and `test` are fractions in [0, 1); each class gets `round(n * f)`.
pub fn stratified<K: Ord + Clone>(labels: &[K], val: f64, test: f64, seed: u64) -> Split {
    let mut rng = Rng::stream(seed, &[0x5711]);
    let mut s = Split::default();
    for g in groups(labels, &mut rng) {
        let n = g.len();
        let n_test = ((n as f64 * test).round() as usize).min(n);
        let n_val = ((n as f64 * val).round() as usize).min(n - n_test);
        s.test.extend_from_slice(&g[..n_test]);
        s.val.extend_from_slice(&g[n_test..n_test + n_val]);
        s.train.extend_from_slice(&g[n_test + n_val..]);
    }
    for v in [&mut s.train, &mut s.val, &mut s.test] {
        v.sort_unstable();
    }
    s
}

/// Every object in every part: each object's episodes are split `val` /
/// `test` / rest on their own (recognition, as VTN's 40 / 10 per object).
pub fn within_object(objects: &[String], val: f64, test: f64, seed: u64) -> Split {
    stratified(objects, val, test, seed)
}

/// Holds out whole objects: `n_test_objects` objects go to test and
/// `n_val_objects` to validation; every episode of an object lands in one part.
pub fn held_out_objects(
    objects: &[String],
    n_val_objects: usize,
    n_test_objects: usize,
    seed: u64,
) -> Split {
    let mut names: Vec<&String> = objects
        .iter()
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    Rng::stream(seed, &[0x0B1E]).shuffle(&mut names);
    let n_test = n_test_objects.min(names.len());
    let n_val = n_val_objects.min(names.len() - n_test);
    let test: Vec<&String> = names[..n_test].to_vec();
    let val: Vec<&String> = names[n_test..n_test + n_val].to_vec();
    let mut s = Split::default();
    for (i, o) in objects.iter().enumerate() {
        if test.contains(&o) {
            s.test.push(i);
        } else if val.contains(&o) {
            s.val.push(i);
        } else {
            s.train.push(i);
        }
    }
    s
}

/// Stratified k-fold: fold `f` of the result is the test part of round `f`;
/// the others are its training part (`val` left empty).
pub fn k_fold<K: Ord + Clone>(labels: &[K], k: usize, seed: u64) -> Vec<Split> {
    let k = k.max(2);
    let mut rng = Rng::stream(seed, &[0xF01D]);
    let mut fold_of = vec![0usize; labels.len()];
    let mut next = 0usize;
    for g in groups(labels, &mut rng) {
        for i in g {
            fold_of[i] = next % k;
            next += 1;
        }
    }
    (0..k)
        .map(|f| Split {
            train: (0..labels.len()).filter(|&i| fold_of[i] != f).collect(),
            val: vec![],
            test: (0..labels.len()).filter(|&i| fold_of[i] == f).collect(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stratified_keeps_class_shares_and_is_reproducible() {
        let labels: Vec<u8> = (0..300).map(|i| if i < 200 { 0 } else { 1 }).collect();
        let s = stratified(&labels, 0.1, 0.2, 3);
        assert_eq!(s, stratified(&labels, 0.1, 0.2, 3));
        assert_ne!(s, stratified(&labels, 0.1, 0.2, 4));
        assert_eq!(s.test.iter().filter(|&&i| labels[i] == 0).count(), 40);
        assert_eq!(s.test.iter().filter(|&&i| labels[i] == 1).count(), 20);
        assert_eq!(s.val.len(), 30);
        let mut all: Vec<usize> = s
            .train
            .iter()
            .chain(&s.val)
            .chain(&s.test)
            .copied()
            .collect();
        all.sort_unstable();
        assert_eq!(all, (0..300).collect::<Vec<_>>());
    }

    #[test]
    fn held_out_objects_never_leak() {
        let objects: Vec<String> = (0..90).map(|i| format!("obj{}", i % 9)).collect();
        let s = held_out_objects(&objects, 1, 2, 11);
        let names = |ix: &[usize]| {
            ix.iter()
                .map(|&i| objects[i].clone())
                .collect::<std::collections::BTreeSet<_>>()
        };
        assert_eq!(names(&s.test).len(), 2);
        assert_eq!(names(&s.val).len(), 1);
        assert!(names(&s.train).is_disjoint(&names(&s.test)));
        assert!(names(&s.train).is_disjoint(&names(&s.val)));
        assert_eq!(s.train.len() + s.val.len() + s.test.len(), 90);
    }

    #[test]
    fn within_object_puts_every_object_in_every_part() {
        // 5 objects x 10 episodes, 20 % test and 10 % val of each object.
        let objects: Vec<String> = (0..50).map(|i| format!("obj{}", i % 5)).collect();
        let s = within_object(&objects, 0.1, 0.2, 7);
        for part in [&s.train, &s.val, &s.test] {
            let names: std::collections::BTreeSet<&String> =
                part.iter().map(|&i| &objects[i]).collect();
            assert_eq!(names.len(), 5);
        }
        for o in 0..5 {
            let of = |ix: &[usize]| ix.iter().filter(|&&i| i % 5 == o).count();
            assert_eq!((of(&s.train), of(&s.val), of(&s.test)), (7, 1, 2));
        }
    }

    #[test]
    fn k_fold_partitions_every_index_once() {
        let labels: Vec<u8> = (0..50).map(|i| (i % 3) as u8).collect();
        let folds = k_fold(&labels, 5, 2);
        let mut seen = [0; 50];
        for f in &folds {
            assert_eq!(f.train.len() + f.test.len(), 50);
            for &i in &f.test {
                seen[i] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c == 1));
        assert!(folds.iter().all(|f| (9..=11).contains(&f.test.len())));
    }
}
