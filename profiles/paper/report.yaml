report: {profile: paper}
