//! Native environments for rocp-gpu (see issue: native environments).
