//! Category groups of the DIPM pair filter (paper Sec. III-B, Table "instance pairs
//! evaluation").
//!
//! A pair of instances is kept only when the groups of its two labels are equal.
//! Labels are the project's class indices: car 0, truck 1, construction_vehicle 2,
//! bus 3, trailer 4, barrier 5, motorcycle 6, bicycle 7, pedestrian 8,
//! traffic_cone 9.

use crate::error::{Error, Result};

/// Number of detection classes in the project's label order.
pub const NUM_CLASSES: usize = 10;

/// The paper's three grouping strategies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    /// (a) collision cost: {barrier, pedestrian, traffic_cone} and the seven others.
    Collision,
    /// (b) CBGS: {car}, {truck, construction_vehicle}, {bus, trailer}, {barrier},
    /// {motorcycle, bicycle}, {pedestrian, traffic_cone}.
    Cbgs,
    /// (c) one group: no pair is removed.
    None,
}

impl Strategy {
    /// Parses `"collision"`, `"cbgs"` or `"none"`; `argument` names the caller's argument.
    pub fn parse(argument: &'static str, name: &str) -> Result<Self> {
        match name {
            "collision" => Ok(Strategy::Collision),
            "cbgs" => Ok(Strategy::Cbgs),
            "none" => Ok(Strategy::None),
            other => Err(Error::invalid(
                argument,
                format!("unknown grouping {other:?}; expected \"collision\", \"cbgs\", \"none\" or a class-to-group list"),
            )),
        }
    }

    /// The class-to-group table of the strategy (index = label).
    pub fn table(self) -> [i64; NUM_CLASSES] {
        match self {
            //             car tr  cv  bus trl bar mot bic ped cone
            Strategy::Collision => [0, 0, 0, 0, 0, 1, 0, 0, 1, 1],
            Strategy::Cbgs => [0, 1, 1, 2, 2, 3, 4, 4, 5, 5],
            Strategy::None => [0; NUM_CLASSES],
        }
    }
}

/// A class-to-group table: `groups[label]` is the group of `label`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GroupTable {
    groups: Vec<i64>,
}

impl GroupTable {
    /// The table of one of the paper's strategies.
    pub fn from_strategy(strategy: Strategy) -> Self {
        GroupTable { groups: strategy.table().to_vec() }
    }

    /// An explicit table (any number of classes, group ids >= 0).
    pub fn from_groups(argument: &'static str, groups: &[i64]) -> Result<Self> {
        if groups.is_empty() {
            return Err(Error::invalid(argument, "the class-to-group table is empty"));
        }
        if let Some((label, g)) = groups.iter().enumerate().find(|(_, g)| **g < 0) {
            return Err(Error::invalid(argument, format!("group ids must be >= 0, class {label} has {g}")));
        }
        Ok(GroupTable { groups: groups.to_vec() })
    }

    /// Number of classes the table covers.
    pub fn num_classes(&self) -> usize {
        self.groups.len()
    }

    /// The group of every label; a label outside `0..num_classes` is an error naming `argument`.
    pub fn groups_of(&self, argument: &'static str, labels: &[i64]) -> Result<Vec<i64>> {
        labels
            .iter()
            .map(|&label| {
                usize::try_from(label).ok().and_then(|l| self.groups.get(l).copied()).ok_or_else(|| {
                    Error::invalid(argument, format!("label {label} is outside the class-to-group table of {} classes", self.groups.len()))
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strategies_group_the_papers_classes() {
        let (car, truck, cv, bus, trailer, barrier, motorcycle, bicycle, ped, cone) = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9);
        let a = Strategy::Collision.table();
        assert!([barrier, ped, cone].iter().all(|&c| a[c] == a[barrier]));
        assert!([car, truck, cv, bus, trailer, motorcycle, bicycle].iter().all(|&c| a[c] == a[car] && a[c] != a[barrier]));
        let b = Strategy::Cbgs.table();
        let same = |x: usize, y: usize| b[x] == b[y];
        assert!(same(truck, cv) && same(bus, trailer) && same(motorcycle, bicycle) && same(ped, cone));
        let mut ids: Vec<i64> = [car, truck, bus, barrier, motorcycle, ped].iter().map(|&c| b[c]).collect();
        ids.dedup();
        assert_eq!(ids.len(), 6, "the six CBGS groups are distinct");
        assert!(Strategy::None.table().iter().all(|&g| g == 0));
    }

    #[test]
    fn parse_and_errors_name_the_argument() {
        assert_eq!(Strategy::parse("grouping", "cbgs").unwrap(), Strategy::Cbgs);
        let err = Strategy::parse("grouping", "bogus").unwrap_err();
        assert!(err.to_string().starts_with("grouping:"));
        let t = GroupTable::from_strategy(Strategy::Cbgs);
        assert_eq!(t.groups_of("labels", &[0, 2, 9]).unwrap(), vec![0, 1, 5]);
        assert!(t.groups_of("camera_labels", &[10]).unwrap_err().to_string().starts_with("camera_labels:"));
        assert!(t.groups_of("lidar_labels", &[-1]).is_err());
        assert!(GroupTable::from_groups("grouping", &[]).is_err());
        assert!(GroupTable::from_groups("grouping", &[0, -2]).is_err());
        let explicit = GroupTable::from_groups("grouping", &[3, 3, 7]).unwrap();
        assert_eq!(explicit.num_classes(), 3);
        assert_eq!(explicit.groups_of("labels", &[2, 0]).unwrap(), vec![7, 3]);
    }
}
