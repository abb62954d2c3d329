report: {profile: smoke}
