//! Why points are dropped, and the counts per reason.

/// Why a point was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum DropReason {
    /// A coordinate is NaN or infinite.
    NonFinite,
    /// A coordinate's magnitude exceeds [`ABSURD_COORD_M`](crate::dims::ABSURD_COORD_M).
    Absurd,
    /// Within 1 mm of the origin (Livox reports "no return" as the origin).
    Origin,
    /// On the vertical axis (`x == 0` and `y == 0`): azimuth undefined.
    VerticalAxis,
    /// Distance `>= d_max`.
    OutOfRange,
    /// Elevation outside the open interval (-7, 52) degrees.
    OutOfFov,
}

impl DropReason {
    /// Every reason, in the order they are tested (and in [`DropCounts::as_array`]).
    pub const ALL: [DropReason; 6] = [
        DropReason::NonFinite,
        DropReason::Absurd,
        DropReason::Origin,
        DropReason::VerticalAxis,
        DropReason::OutOfRange,
        DropReason::OutOfFov,
    ];

    /// A stable small code (1..=6), used by fixtures.
    pub const fn code(self) -> u8 {
        match self {
            DropReason::NonFinite => 1,
            DropReason::Absurd => 2,
            DropReason::Origin => 3,
            DropReason::VerticalAxis => 4,
            DropReason::OutOfRange => 5,
            DropReason::OutOfFov => 6,
        }
    }

    /// A short snake_case name, for logs.
    pub const fn name(self) -> &'static str {
        match self {
            DropReason::NonFinite => "non_finite",
            DropReason::Absurd => "absurd",
            DropReason::Origin => "origin",
            DropReason::VerticalAxis => "vertical_axis",
            DropReason::OutOfRange => "out_of_range",
            DropReason::OutOfFov => "out_of_fov",
        }
    }
}

impl core::fmt::Display for DropReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// Points dropped, per reason (saturating counters).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DropCounts {
    /// See [`DropReason::NonFinite`].
    pub non_finite: u32,
    /// See [`DropReason::Absurd`].
    pub absurd: u32,
    /// See [`DropReason::Origin`].
    pub origin: u32,
    /// See [`DropReason::VerticalAxis`].
    pub vertical_axis: u32,
    /// See [`DropReason::OutOfRange`].
    pub out_of_range: u32,
    /// See [`DropReason::OutOfFov`].
    pub out_of_fov: u32,
}

impl DropCounts {
    /// Counts one drop.
    #[inline]
    pub fn add(&mut self, reason: DropReason) {
        let c = self.get_mut(reason);
        *c = c.saturating_add(1);
    }

    /// Adds another set of counts.
    pub fn merge(&mut self, other: &DropCounts) {
        for (a, b) in DropReason::ALL.iter().zip(other.as_array()) {
            let c = self.get_mut(*a);
            *c = c.saturating_add(b);
        }
    }

    fn get_mut(&mut self, reason: DropReason) -> &mut u32 {
        match reason {
            DropReason::NonFinite => &mut self.non_finite,
            DropReason::Absurd => &mut self.absurd,
            DropReason::Origin => &mut self.origin,
            DropReason::VerticalAxis => &mut self.vertical_axis,
            DropReason::OutOfRange => &mut self.out_of_range,
            DropReason::OutOfFov => &mut self.out_of_fov,
        }
    }

    /// The counts in [`DropReason::ALL`] order.
    pub const fn as_array(&self) -> [u32; 6] {
        [
            self.non_finite,
            self.absurd,
            self.origin,
            self.vertical_axis,
            self.out_of_range,
            self.out_of_fov,
        ]
    }

    /// From per-code counts.
    pub fn from_tally(t: &CodeTally) -> Self {
        let mut d = DropCounts::default();
        for r in DropReason::ALL {
            *d.get_mut(r) = t.0[usize::from(r.code())];
        }
        d
    }

    /// All drops.
    pub fn total(&self) -> u32 {
        self.as_array().iter().fold(0u32, |a, b| a.saturating_add(*b))
    }
}

/// Classification codes: 0 = kept, then each [`DropReason::code`].
pub const CODES: usize = DropReason::ALL.len() + 1;

/// Points per classification code (index = [`DropReason::code`], 0 = kept): what the
/// chunked paths count, in registers, before a [`DropCounts`] is made of it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CodeTally(pub [u32; CODES]);

impl CodeTally {
    /// Points kept.
    pub const fn kept(&self) -> u32 {
        self.0[0]
    }
}

// Every reason's code indexes the tally, and the codes are 1..=6 in `ALL`'s order.
const _: () = {
    let mut i = 0;
    while i < DropReason::ALL.len() {
        assert!(DropReason::ALL[i].code() as usize == i + 1);
        i += 1;
    }
};
