//! The tensor kinds (representations §3).

use super::error::TensorsError;

/// Which tensor a bin becomes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Representation {
    /// The reference's 3-channel (BGR) event image, representations §3.1.
    Frame,
    /// Per-pixel ON/OFF counts, representations §3.2.
    Histogram,
    /// The E2VID/E2Depth voxel grid with `bins` temporal bins, representations §3.3.
    Voxel { bins: usize },
    /// Exponentially decayed latest-event time per pixel and polarity, representations §3.4.
    TimeSurface,
}

impl Representation {
    /// Number of channels `C` of the `[C, H, W]` tensor.
    pub fn channels(&self) -> usize {
        match self {
            Representation::Frame => 3,
            Representation::Histogram | Representation::TimeSurface => 2,
            Representation::Voxel { bins } => *bins,
        }
    }
}

impl std::str::FromStr for Representation {
    type Err = TensorsError;

    /// `frame | histogram | voxel | voxel:B | time_surface` (`voxel` is `voxel:5`).
    fn from_str(s: &str) -> Result<Self, TensorsError> {
        let bad = || TensorsError::UnknownRepresentation {
            given: s.to_string(),
        };
        match s.trim() {
            "frame" => Ok(Representation::Frame),
            "histogram" => Ok(Representation::Histogram),
            "voxel" => Ok(Representation::Voxel { bins: 5 }),
            "time_surface" => Ok(Representation::TimeSurface),
            other => {
                let b = other.strip_prefix("voxel:").ok_or_else(bad)?;
                let bins: usize = b.parse().map_err(|_| bad())?;
                if bins == 0 {
                    return Err(bad());
                }
                Ok(Representation::Voxel { bins })
            }
        }
    }
}

impl std::fmt::Display for Representation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Representation::Frame => f.write_str("frame"),
            Representation::Histogram => f.write_str("histogram"),
            Representation::Voxel { bins } => write!(f, "voxel:{bins}"),
            Representation::TimeSurface => f.write_str("time_surface"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_counts_channels() {
        assert_eq!("voxel".parse::<Representation>().unwrap().channels(), 5);
        assert_eq!(
            "voxel:3".parse::<Representation>().unwrap(),
            Representation::Voxel { bins: 3 }
        );
        assert_eq!("frame".parse::<Representation>().unwrap().channels(), 3);
        assert_eq!(
            "time_surface".parse::<Representation>().unwrap().channels(),
            2
        );
        let e = "voxel:0".parse::<Representation>().unwrap_err().to_string();
        assert!(e.contains("voxel:B"), "{e}");
        assert!("rgb".parse::<Representation>().is_err());
        for r in ["frame", "histogram", "voxel:5", "time_surface"] {
            assert_eq!(r.parse::<Representation>().unwrap().to_string(), r);
        }
    }
}
