//! The Intelligent Driver Model (Treiber et al.): longitudinal acceleration
//! from own speed, desired speed and the gap to a leader.

use crate::fmath::DetMath;
/// IDM parameters.
#[derive(Debug, Clone, Copy)]
pub struct Idm {
    /// Maximum acceleration, m/s².
    pub a_max: f32,
    /// Comfortable deceleration, m/s².
    pub b: f32,
    /// Minimum bumper-to-bumper gap at standstill, m.
    pub s0: f32,
    /// Desired time headway, s.
    pub headway: f32,
}

impl Idm {
    pub const CAR: Idm = Idm {
        a_max: 1.4,
        b: 2.0,
        s0: 2.5,
        headway: 1.3,
    };

    /// Acceleration at speed `v` toward desired speed `v0`, with an optional
    /// leader at bumper gap `gap` moving at `v_lead` along our path.
    pub fn accel(&self, v: f32, v0: f32, leader: Option<(f32, f32)>) -> f32 {
        let v = v.max(0.0);
        // Above the desired speed (e.g. before a curve) IDM's free term brakes
        // too weakly; a proportional term keeps to the speed cap.
        let free = if v0 <= 0.05 {
            -self.b
        } else if v > v0 {
            -(1.5 * (v - v0)).min(self.b * 1.5)
        } else {
            self.a_max * (1.0 - (v / v0).dpowi(4))
        };
        match leader {
            None => free,
            Some((gap, v_lead)) => {
                let dv = v - v_lead;
                let s_star = self.s0
                    + (v * self.headway + v * dv / (2.0 * (self.a_max * self.b).sqrt())).max(0.0);
                let gap = gap.max(0.1);
                free.min(self.a_max) - self.a_max * (s_star / gap).dpowi(2)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn free_road_accelerates_to_desired_speed() {
        let m = Idm::CAR;
        assert!((m.accel(0.0, 10.0, None) - m.a_max).abs() < 1e-6);
        assert!(m.accel(10.0, 10.0, None).abs() < 1e-6);
        assert!(m.accel(12.0, 10.0, None) < -1.0);
        assert!(m.accel(10.01, 10.0, None) > -0.1);
    }

    #[test]
    fn brakes_for_close_slow_leader_and_follows_far_one() {
        let m = Idm::CAR;
        assert!(m.accel(10.0, 12.0, Some((8.0, 0.0))) < -3.0);
        let far = m.accel(10.0, 12.0, Some((200.0, 10.0)));
        assert!(far > 0.0 && far < m.a_max);
        // At the equilibrium gap s0 + v T behind an equally fast leader, IDM holds speed
        // except for the (small) free-road term.
        let eq = m.accel(10.0, 1e6, Some((m.s0 + 10.0 * m.headway, 10.0)));
        assert!(eq.abs() < 1e-3, "{eq}");
    }
}
