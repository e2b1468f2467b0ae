//! TODO(owner): see the issue assigned to this module.
