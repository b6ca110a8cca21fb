//! Accuracy and consistency of the `tight` filter on the in-test simulator.

mod tight_support;

use tight_support::*;
